"""Tests for vslam.io: dataset readers, trajectory files and PLY point clouds."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vslam.frames import StereoSequence
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import invert_se3, make_se3
from vslam.io import (
    EurocSequence,
    FolderSequence,
    KittiSequence,
    SequenceError,
    TrajectoryFormatError,
    interpolate_poses,
    nearest_timestamps,
    open_sequence,
    read_euroc,
    read_kitti,
    read_ply,
    read_tum,
    validate,
    write_euroc,
    write_folder_sequence,
    write_kitti,
    write_ply,
    write_tum,
)

W, H = 64, 48


# --------------------------------------------------------------------------- helpers


def shared_data_dir(name: str) -> Path:
    """`../shared/data/<name>` relative to the project root; skip (or fail in CI) when absent."""
    path = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / name
    if not path.is_dir():
        reason = f"real data folder {path} is absent"
        if os.environ.get("VSLAM_REQUIRE_DATA") == "1":
            pytest.fail(reason + " and VSLAM_REQUIRE_DATA=1")
        pytest.skip(reason)
    return path


def random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) random world_from_cam poses, translations within +-50 m."""
    rots = Rotation.random(n, random_state=rng).as_matrix()
    return np.stack([make_se3(R, rng.uniform(-50, 50, 3)) for R in rots])


def textured(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w), dtype=np.uint8)


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def make_kitti(
    root: Path,
    n: int = 4,
    dirs: tuple[str, str] = ("image_0", "image_1"),
    prefixed: bool = True,
    times: bool = True,
    poses: bool = True,
    p1_tx: float = -0.54 * 700.0,
) -> Path:
    """A tiny KITTI-layout sequence: n 64x48 pairs, calib.txt, times.txt, poses.txt."""
    for i in range(n):
        write_png(root / dirs[0] / f"{i:06d}.png", textured(H, W, 2 * i))
        write_png(root / dirs[1] / f"{i:06d}.png", textured(H, W, 2 * i + 1))
    p0 = [700.0, 0, 31.5, 0, 0, 700.0, 23.5, 0, 0, 0, 1, 0]
    p1 = [700.0, 0, 31.5, p1_tx, 0, 700.0, 23.5, 0, 0, 0, 1, 0]
    rows = [" ".join(f"{v:.12e}" for v in p) for p in (p0, p1)]
    if prefixed:
        p2 = [700.0, 0, 31.5, 44.0, 0, 700.0, 23.5, 0.2, 0, 0, 1, 0.003]
        text = f"P0: {rows[0]}\nP1: {rows[1]}\nP2: {' '.join(map(str, p2))}\nTr: 1 2 3\n"
    else:
        text = f"{rows[0]}\n{rows[1]}"
    (root / "calib.txt").write_text(text)
    if times:
        (root / "times.txt").write_text("".join(f"{0.1037 * i:.6e}\n" for i in range(n)))
    if poses:
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 2, 3] = np.arange(n) * 1.2
        write_kitti(root / "poses.txt", T)
    return root


# --------------------------------------------------------------------------- trajectories


def test_tum_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    poses = random_poses(20, rng)
    ts = 1.4e9 + np.cumsum(rng.uniform(0.01, 0.1, 20))
    path = tmp_path / "sub" / "traj.tum"
    write_tum(path, poses, ts)
    got, got_t = read_tum(path)
    np.testing.assert_allclose(got, poses, atol=1e-6)
    np.testing.assert_allclose(got_t, ts, atol=1e-6)
    assert got.dtype == np.float64 and got.shape == (20, 4, 4)


def test_tum_reader_skips_comments_and_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "t.txt"
    path.write_text("# header\n\n0.5 1 2 3 0 0 0 1\n  # indented comment\n1.5 1 2 3 0 0 1 0\n")
    poses, ts = read_tum(path)
    np.testing.assert_allclose(ts, [0.5, 1.5])
    np.testing.assert_allclose(poses[0], make_se3(np.eye(3), [1, 2, 3]))
    np.testing.assert_allclose(poses[1, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_kitti_trajectory_round_trip(tmp_path: Path) -> None:
    poses = random_poses(15, np.random.default_rng(1))
    write_kitti(tmp_path / "k.txt", poses)
    np.testing.assert_allclose(read_kitti(tmp_path / "k.txt"), poses, atol=1e-6)


def test_euroc_trajectory_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    poses = random_poses(12, rng)
    ts = 1403636579.0 + np.arange(12) * 0.05
    path = tmp_path / "e.csv"
    write_euroc(path, poses, ts)
    assert path.read_text().startswith("#timestamp [ns],p_RS_R_x [m]")
    assert path.read_text().splitlines()[1].split(",")[0] == "1403636579000000000"
    got, got_t = read_euroc(path)
    np.testing.assert_allclose(got, poses, atol=1e-6)
    np.testing.assert_allclose(got_t, ts, atol=1e-6)


@pytest.mark.parametrize(
    ("reader", "text", "needle"),
    [
        (read_tum, "0 0 0 0 0 0 0 1\n1 2 3\n", "line 2"),
        (read_tum, "# c\n0 0 0 x 0 0 0 1\n", "line 2"),
        (read_tum, "0 0 0 0 0 0 0 0\n", "line 1"),
        (read_kitti, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0\n", "line 2"),
        (read_euroc, "#h\n100,1,2,3,1,0,0,0\nabc,1,2,3,1,0,0,0\n", "line 3"),
        (read_euroc, "100,1,2,3,1,0,0\n", "line 1"),
    ],
)
def test_malformed_trajectory_lines(tmp_path: Path, reader, text: str, needle: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(TrajectoryFormatError, match=needle) as info:
        reader(path)
    assert "bad.txt" in str(info.value)
    assert isinstance(info.value, SequenceError)


def test_missing_trajectory_file(tmp_path: Path) -> None:
    with pytest.raises(SequenceError, match="missing"):
        read_tum(tmp_path / "nope.txt")


def test_trajectory_writer_rejects_bad_shapes(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="shape"):
        write_tum(tmp_path / "x", np.zeros((3, 3, 4)), np.zeros(3))
    with pytest.raises(ValueError, match="timestamps"):
        write_euroc(tmp_path / "x", np.tile(np.eye(4), (3, 1, 1)), np.zeros(2))


def test_interpolate_poses() -> None:
    a = make_se3(np.eye(3), [0, 0, 0])
    b = make_se3(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [2, 0, 0])
    out = interpolate_poses(np.stack([a, b]), np.array([0.0, 1.0]), np.array([-1.0, 0.5, 2.0]))
    np.testing.assert_allclose(out[0], a)
    np.testing.assert_allclose(out[2], b, atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], [1, 0, 0])
    expected = Rotation.from_euler("z", 45, degrees=True).as_matrix()
    np.testing.assert_allclose(out[1, :3, :3], expected, atol=1e-12)


# --------------------------------------------------------------------------- PLY


@pytest.mark.parametrize("with_colors", [False, True])
def test_ply_round_trip(tmp_path: Path, with_colors: bool) -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 10, (100, 3))
    cols = rng.integers(0, 256, (100, 3), dtype=np.uint8) if with_colors else None
    path = tmp_path / "cloud.ply"
    write_ply(path, pts, cols)
    raw = path.read_bytes()
    assert raw.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert (b"property uchar red" in raw) == with_colors
    got, got_c = read_ply(path)
    np.testing.assert_allclose(got, pts, rtol=1e-6, atol=1e-5)
    if with_colors:
        np.testing.assert_array_equal(got_c, cols)
    else:
        assert got_c is None


def test_ply_double_and_empty(tmp_path: Path) -> None:
    pts = np.array([[1e6 + 0.123456789, -2.0, 3.0]])
    write_ply(tmp_path / "d.ply", pts, double=True)
    np.testing.assert_array_equal(read_ply(tmp_path / "d.ply")[0], pts)
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)))
    assert read_ply(tmp_path / "e.ply")[0].shape == (0, 3)


def test_ply_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        write_ply(tmp_path / "a.ply", np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 2.0]]))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        write_ply(tmp_path / "a.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="uint8"):
        write_ply(tmp_path / "a.ply", np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="shape"):
        write_ply(tmp_path / "a.ply", np.zeros((4, 3)), np.zeros((3, 3), np.uint8))
    write_ply(tmp_path / "t.ply", np.ones((10, 3)))
    (tmp_path / "t.ply").write_bytes((tmp_path / "t.ply").read_bytes()[:-5])
    with pytest.raises(SequenceError, match="truncated"):
        read_ply(tmp_path / "t.ply")


# --------------------------------------------------------------------------- folder format


def small_camera(w: int = W, h: int = H) -> StereoCamera:
    return StereoCamera(PinholeCamera(fx=50.0, fy=51.0, cx=31.5, cy=23.5, width=w, height=h), 0.12)


def test_folder_round_trip_with_groundtruth(tmp_path: Path) -> None:
    cam = small_camera()
    n = 5
    pairs = [(textured(H, W, i), textured(H, W, 100 + i)) for i in range(n)]
    ts = 12.5 + np.arange(n) / 15.0
    gt = random_poses(n, np.random.default_rng(4))
    out = write_folder_sequence(tmp_path / "seq", cam, iter(pairs), ts, gt)
    seq = open_sequence(out)
    assert isinstance(seq, FolderSequence) and isinstance(seq, StereoSequence)
    assert len(seq) == n and seq.name == "seq"
    assert seq.camera == cam
    np.testing.assert_allclose(seq.timestamps, ts, atol=1e-9)
    assert seq.groundtruth is not None
    np.testing.assert_allclose(seq.groundtruth, gt, atol=1e-6)
    frames = list(seq)
    for i, (f, (left, right)) in enumerate(zip(frames, pairs, strict=True)):
        assert f.index == i and f.timestamp == pytest.approx(ts[i])
        np.testing.assert_array_equal(f.left, left)
        np.testing.assert_array_equal(f.right, right)
    assert seq.frame(-1).index == n - 1
    with pytest.raises(IndexError):
        seq.frame(n)
    assert validate(seq) == n
    short = open_sequence(out, max_frames=2)
    assert len(short) == 2 and short.groundtruth.shape == (2, 4, 4)
    assert short.timestamps.shape == (2,)


def test_folder_writer_refuses_stale_images_and_bad_sizes(tmp_path: Path) -> None:
    cam = small_camera()
    pairs = [(textured(H, W, i), textured(H, W, i + 1)) for i in range(3)]
    write_folder_sequence(tmp_path / "s", cam, pairs, np.arange(3.0))
    with pytest.raises(FileExistsError):
        write_folder_sequence(tmp_path / "s", cam, pairs[:2], np.arange(2.0))
    write_folder_sequence(tmp_path / "s", cam, pairs[:2], np.arange(2.0), overwrite=True)
    assert len(open_sequence(tmp_path / "s")) == 2
    with pytest.raises(ValueError, match="camera is 64x48"):
        write_folder_sequence(tmp_path / "t", cam, [(np.zeros((5, 5), np.uint8),) * 2], [0.0])
    with pytest.raises(ValueError, match="2 frames for 3 timestamps"):
        write_folder_sequence(tmp_path / "u", cam, pairs[:2], np.arange(3.0))


def test_folder_defaults_and_groundtruth_by_timestamp(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    for i in range(4):
        write_png(root / "left" / f"f{i}.jpg", textured(H, W, i))
        write_png(root / "right" / f"f{i}.jpg", textured(H, W, i + 9))
    (root / "calib.yaml").write_text(
        "fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nbaseline: 0.1\nwidth: 64\nheight: 48\nrate_hz: 20\n"
    )
    seq = open_sequence(root)
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.05, 0.1, 0.15])
    assert seq.groundtruth is None
    # Ground truth at twice the frame rate, slightly jittered: matched by nearest time.
    gt_t = np.arange(8) * 0.025 + 0.0004
    gt = random_poses(8, np.random.default_rng(5))
    write_tum(root / "groundtruth.txt", gt, gt_t)
    seq = open_sequence(root)
    np.testing.assert_allclose(seq.groundtruth, gt[::2], atol=1e-6)
    # No pose within 1 ms of some frame -> count mismatch error.
    write_tum(root / "groundtruth.txt", gt[:3], gt_t[:3] + 0.003)
    with pytest.raises(SequenceError, match="groundtruth.txt: ground-truth count mismatch"):
        open_sequence(root)


def write_folder_calib(root: Path, **overrides: object) -> None:
    calib = {"fx": 50, "fy": 50, "cx": 31.5, "cy": 23.5, "baseline": 0.1, "width": W, "height": H}
    calib.update(overrides)
    root.mkdir(parents=True, exist_ok=True)
    (root / "calib.yaml").write_text("".join(f"{k}: {v}\n" for k, v in calib.items()))


def make_folder(root: Path, n: int = 3, **calib: object) -> Path:
    write_folder_calib(root, **calib)
    for i in range(n):
        write_png(root / "left" / f"{i:06d}.png", textured(H, W, i))
        write_png(root / "right" / f"{i:06d}.png", textured(H, W, i + 50))
    return root


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"baseline": -0.1}, r"baseline = -0.1 m must be positive \(the right camera"),
        ({"fx": 0}, "fx = 0 px must be positive"),
        ({"fy": "abc"}, "cannot parse number 'abc'"),
        ({"width": 63}, r"differs from the expected 63x48"),
    ],
)
def test_folder_bad_calibration(tmp_path: Path, overrides: dict, needle: str) -> None:
    root = make_folder(tmp_path / "s", **overrides)
    with pytest.raises(SequenceError, match=needle) as info:
        open_sequence(root)
    assert "calib.yaml" in str(info.value) or "000000.png" in str(info.value)


def test_folder_missing_calib_and_keys(tmp_path: Path) -> None:
    root = make_folder(tmp_path / "s")
    (root / "calib.yaml").write_text("fx: 50\nfy: 50\n")
    with pytest.raises(SequenceError, match=r"calib.yaml: calibration is missing key\(s\) cx"):
        open_sequence(root)
    (root / "calib.yaml").unlink()
    with pytest.raises(SequenceError, match="calib.yaml: calibration file is missing"):
        FolderSequence(root)


def test_folder_name_mismatch_and_empty(tmp_path: Path) -> None:
    root = make_folder(tmp_path / "s")
    (root / "right" / "000002.png").rename(root / "right" / "000009.png")
    with pytest.raises(SequenceError, match="000002.png only in left"):
        open_sequence(root)
    root2 = tmp_path / "e"
    write_folder_calib(root2)
    (root2 / "left").mkdir()
    (root2 / "right").mkdir()
    with pytest.raises(SequenceError, match="left image folder is empty"):
        open_sequence(root2)


def test_folder_times_count_mismatch(tmp_path: Path) -> None:
    root = make_folder(tmp_path / "s")
    (root / "times.txt").write_text("0\n0.1\n")
    with pytest.raises(SequenceError, match="times.txt: 2 timestamps for 3 frames"):
        open_sequence(root)
    (root / "times.txt").write_text("0\n0.2\n0.1\n")
    with pytest.raises(SequenceError, match="strictly increasing"):
        open_sequence(root)


# --------------------------------------------------------------------------- KITTI layouts


def test_kitti_layout(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "00")
    seq = open_sequence(root)
    assert isinstance(seq, KittiSequence) and isinstance(seq, StereoSequence)
    assert len(seq) == 4
    assert (seq.camera.width, seq.camera.height) == (W, H)
    assert seq.camera.fx == 700.0 and seq.camera.left.cy == 23.5
    assert seq.camera.baseline == pytest.approx(0.54)
    np.testing.assert_allclose(seq.timestamps, 0.1037 * np.arange(4))
    assert seq.groundtruth is not None
    np.testing.assert_allclose(seq.groundtruth[:, 2, 3], [0, 1.2, 2.4, 3.6])
    frames = list(seq)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    np.testing.assert_array_equal(frames[2].left, textured(H, W, 4))
    np.testing.assert_array_equal(frames[2].right, textured(H, W, 5))
    assert len(KittiSequence(root, max_frames=3)) == 3


def test_kitti_variant_without_prefix_times_or_poses(tmp_path: Path) -> None:
    root = make_kitti(
        tmp_path / "a", dirs=("image_l", "image_r"), prefixed=False, times=False, poses=False
    )
    seq = open_sequence(root)
    assert isinstance(seq, KittiSequence)
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1, 0.2, 0.3])
    assert seq.groundtruth is None
    T = np.tile(np.eye(4), (4, 1, 1))
    write_kitti(tmp_path / "gt.txt", T)
    seq = KittiSequence(root, poses_path=tmp_path / "gt.txt")
    np.testing.assert_allclose(seq.groundtruth, T)


def test_kitti_colour_images_are_converted(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "c", n=2, poses=False)
    colour = np.dstack([textured(H, W, 7)] * 3)
    write_png(root / "image_0" / "000001.png", colour)
    f = open_sequence(root).frame(1)
    assert f.left.shape == (H, W) and f.left.dtype == np.uint8
    np.testing.assert_array_equal(f.left, textured(H, W, 7))


@pytest.mark.parametrize("payload", [b"garbage, not an image", "truncated"])
def test_corrupt_image_named(tmp_path: Path, payload: bytes | str) -> None:
    root = make_kitti(tmp_path / "k")
    bad = root / "image_1" / "000002.png"
    data = bad.read_bytes()[:60] if payload == "truncated" else payload
    bad.write_bytes(data)
    seq = open_sequence(root)  # frame 0 is fine: opens
    assert seq.frame(1).index == 1
    with pytest.raises(SequenceError, match=r"image_1/000002.png: unreadable or corrupt"):
        seq.frame(2)
    with pytest.raises(SequenceError, match="000002.png"):
        validate(seq)
    # A corrupt first frame is caught at open time.
    (root / "image_0" / "000000.png").write_bytes(b"")
    with pytest.raises(SequenceError, match="000000.png"):
        open_sequence(root)


def test_kitti_missing_calib(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "k")
    (root / "calib.txt").unlink()
    with pytest.raises(SequenceError, match="calib.txt: calibration file is missing"):
        open_sequence(root)


def test_kitti_negative_baseline(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "k", p1_tx=+300.0)
    with pytest.raises(SequenceError, match="calib.txt: baseline = -0.428.* m must be positive"):
        open_sequence(root)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("P0: 1 2 3\nP1: 1 2 3\n", "line 1: P0 needs 12 numbers"),
        ("P0: 700 0 31 0 0 700 23 0 0 0 1 0\nP2: 1\n", "missing P1"),
        ("700 0 31 0 0 700 23 0 0 0 1 zz\n700 0 31 -300 0 700 23 0 0 0 1 0\n", "'zz'"),
        ("700 0 31 0 0 700 23 0 0 0 1 0\n", "expected two lines"),
        ("P0: -7 0 31 0 0 7 23 0 0 0 1 0\nP1: -7 0 31 3 0 7 23 0 0 0 1 0\n", "focal"),
        ("P0: 700 0 31 0 0 700 23 0 0 0 1 0\nP1: 690 0 31 -300 0 700 23 0 0 0 1 0\n", "fx"),
    ],
)
def test_kitti_bad_calib(tmp_path: Path, text: str, needle: str) -> None:
    root = make_kitti(tmp_path / "k")
    (root / "calib.txt").write_text(text)
    with pytest.raises(SequenceError, match=needle) as info:
        open_sequence(root)
    assert "calib.txt" in str(info.value)


def test_kitti_count_mismatches(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "k")
    write_kitti(root / "poses.txt", np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(SequenceError, match="poses.txt: ground-truth count mismatch: 3 poses"):
        open_sequence(root)
    (root / "poses.txt").unlink()
    (root / "times.txt").write_text("0\n")
    with pytest.raises(SequenceError, match="times.txt: 1 timestamps for 4 frames"):
        open_sequence(root)
    (root / "times.txt").unlink()
    (root / "image_1" / "000003.png").unlink()
    with pytest.raises(SequenceError, match="left/right image count mismatch: 4 .* vs 3"):
        open_sequence(root)


def test_kitti_size_mismatches(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "k", poses=False)
    write_png(root / "image_0" / "000002.png", textured(H, W + 2, 0))
    seq = open_sequence(root)
    with pytest.raises(SequenceError, match=r"000002.png: image size 66x48 differs .* 64x48"):
        seq.frame(2)
    # Right frame 0 differing from left frame 0 is caught at open time.
    write_png(root / "image_1" / "000000.png", textured(H - 1, W, 0))
    with pytest.raises(SequenceError, match=r"image_1/000000.png: image size 64x47"):
        open_sequence(root)


def test_empty_image_folder(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "k", n=1)
    for p in (root / "image_0").iterdir():
        p.unlink()
    with pytest.raises(SequenceError, match="image_0: left image folder is empty"):
        open_sequence(root)


def test_unknown_layout(tmp_path: Path) -> None:
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "readme.txt").write_text("hi")
    with pytest.raises(SequenceError, match="unrecognised sequence layout") as info:
        open_sequence(tmp_path / "junk")
    for word in ("calib.yaml", "image_0/", "image_l/", "mav0/"):
        assert word in str(info.value)
    with pytest.raises(SequenceError, match="does not exist"):
        open_sequence(tmp_path / "nothing")


def test_max_frames_validation(tmp_path: Path) -> None:
    root = make_kitti(tmp_path / "k", n=2)
    with pytest.raises(ValueError, match="max_frames"):
        open_sequence(root, max_frames=0)
    assert len(open_sequence(root, max_frames=10)) == 2


# --------------------------------------------------------------------------- EuRoC


EW, EH = 160, 120
K0 = np.array([[120.0, 0, 79.0], [0, 121.0, 60.5], [0, 0, 1]])
K1 = np.array([[118.0, 0, 81.0], [0, 119.0, 58.0], [0, 0, 1]])
D0 = np.array([-0.12, 0.015, 0.0008, -0.0005])
D1 = np.array([-0.10, 0.010, -0.0004, 0.0006])
# EuRoC-like mounting: camera rotated 90 deg about the body z axis.
BODY_FROM_CAM0 = make_se3(
    Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.02, -0.06, 0.01]
)
CAM0_FROM_CAM1 = make_se3(
    Rotation.from_euler("xyz", [0.4, -0.8, 0.3], degrees=True).as_matrix(), [0.11, 0.002, -0.001]
)
BODY_FROM_CAM1 = BODY_FROM_CAM0 @ CAM0_FROM_CAM1
POINTS_CAM0 = np.array([[0.05, -0.03, 1.5], [-0.1, 0.05, 2.0], [0.12, 0.08, 3.0], [0.0, 0.0, 2.5]])


def sensor_yaml(T: np.ndarray, K: np.ndarray, D: np.ndarray) -> str:
    data = ", ".join(f"{v:.15g}" for v in T.reshape(-1))
    return (
        "%YAML:1.0\n"
        "# General sensor definitions.\n"
        "sensor_type: camera\ncomment: VI-Sensor (test)\n\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\n\n"
        f"rate_hz: 20\nresolution: [{EW}, {EH}]\ncamera_model: pinhole\n"
        f"intrinsics: [{K[0, 0]}, {K[1, 1]}, {K[0, 2]}, {K[1, 2]}] #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\n"
        f"distortion_coefficients: [{', '.join(map(str, D))}]\n"
    )


def blob_image(uv: np.ndarray) -> np.ndarray:
    """(EH, EW) uint8 image with a Gaussian blob (sigma 2.5 px) centred at pixel uv."""
    ys, xs = np.mgrid[0:EH, 0:EW]
    g = np.exp(-((xs - uv[0]) ** 2 + (ys - uv[1]) ** 2) / (2 * 2.5**2))
    return np.round(20 + 230 * g).astype(np.uint8)


def project_raw(points: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    uv, _ = cv2.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    return uv.reshape(-1, 2)


def make_euroc(root: Path, with_gt: bool = True) -> Path:
    """A tiny EuRoC ASL dataset: one blob per frame, cam1 has one extra unpaired image."""
    mav0 = root / "mav0"
    ns = [1_403_636_579_763_555_584 + i * 50_000_000 for i in range(len(POINTS_CAM0))]
    uv0 = project_raw(POINTS_CAM0, K0, D0)
    pts1 = (POINTS_CAM0 - CAM0_FROM_CAM1[:3, 3]) @ CAM0_FROM_CAM1[:3, :3]  # cam1_from_cam0
    uv1 = project_raw(pts1, K1, D1)
    for cam, T, K, D, uv in (
        ("cam0", BODY_FROM_CAM0, K0, D0, uv0),
        ("cam1", BODY_FROM_CAM1, K1, D1, uv1),
    ):
        (mav0 / cam).mkdir(parents=True)
        (mav0 / cam / "sensor.yaml").write_text(sensor_yaml(T, K, D))
        stamps = ns + ([ns[-1] + 25_000_000] if cam == "cam1" else [])
        lines = ["#timestamp [ns],filename"]
        for i, t in enumerate(stamps):
            write_png(mav0 / cam / "data" / f"{t}.png", blob_image(uv[min(i, len(uv) - 1)]))
            lines.append(f"{t},{t}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(lines) + "\n")
    if with_gt:
        gt_dir = mav0 / "state_groundtruth_estimate0"
        gt_dir.mkdir()
        rows = [
            "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
            "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], ..."
        ]
        # Body moves along world x at 1 m/s with identity attitude; starts after frame 0.
        for k in range(40):
            t = ns[0] + 10_000_000 + k * 5_000_000
            x = (t - ns[0]) * 1e-9
            rows.append(f"{t},{x},0,0,1,0,0,0,1,0,0,0,0,0,0,0,0")
        (gt_dir / "data.csv").write_text("\n".join(rows) + "\n")
    return root


def blob_centroid(img: np.ndarray) -> np.ndarray:
    w = np.clip(img.astype(np.float64) - 60.0, 0, None)
    ys, xs = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


def test_euroc_camera_folders_that_are_links_name_images_inside_the_sequence(
    tmp_path: Path,
) -> None:
    """mav0/cam0 and mav0/cam1 as symbolic links to another disk: the keyframes' image names
    (what map.npz and the COLMAP export record) stay inside the sequence folder, as COLMAP looks
    them up (the names were the resolved paths made relative to the resolved folder, which
    raised ValueError after the last frame and wrote nothing)."""
    import shutil

    from vslam.outputs import image_name

    store = make_euroc(tmp_path / "store")
    root = tmp_path / "MH_01"
    (root / "mav0").mkdir(parents=True)
    for cam in ("cam0", "cam1"):
        (root / "mav0" / cam).symlink_to(store / "mav0" / cam, target_is_directory=True)
    gt = "state_groundtruth_estimate0"
    shutil.copytree(store / "mav0" / gt, root / "mav0" / gt)
    seq = open_sequence(root)
    names = [image_name(p, root) for p in seq.left_paths]
    assert names and all(n.startswith("mav0/cam0/data/") for n in names), names
    assert image_name(seq.left_paths[0], root.resolve()) == names[0]  # a resolved root too


def test_euroc_rectification_and_frames(tmp_path: Path) -> None:
    root = make_euroc(tmp_path / "MH_99", with_gt=False)
    seq = open_sequence(root)
    assert isinstance(seq, EurocSequence) and isinstance(seq, StereoSequence)
    assert seq.name == "MH_99"
    assert len(seq) == len(POINTS_CAM0)  # the unpaired cam1 image is skipped
    cam = seq.camera
    assert (cam.width, cam.height) == (EW, EH)
    assert not cam.left.has_distortion
    assert 80 < cam.fx < 160 and 0 < cam.left.cx < EW and 0 < cam.left.cy < EH
    assert cam.baseline == pytest.approx(np.linalg.norm(CAM0_FROM_CAM1[:3, 3]), rel=1e-6)
    assert seq.timestamps[1] - seq.timestamps[0] == pytest.approx(0.05, abs=1e-6)
    assert seq.groundtruth is None
    # End to end: each frame's blob lands where the rectified stereo camera projects the point.
    expected = cam.project((seq.rect_from_cam0[:3, :3] @ POINTS_CAM0.T).T)
    for frame, (uL, uR, v) in zip(seq, expected, strict=True):
        assert frame.left.shape == (EH, EW) and frame.left.dtype == np.uint8
        cl, cr = blob_centroid(frame.left), blob_centroid(frame.right)
        assert cl == pytest.approx([uL, v], abs=0.3)
        assert cr == pytest.approx([uR, v], abs=0.3)
    assert validate(seq) == len(seq)


def test_euroc_groundtruth(tmp_path: Path) -> None:
    root = make_euroc(tmp_path / "ds")
    seq = EurocSequence(root / "mav0")  # the mav0 folder itself works too
    assert seq.name == "ds"
    # Frame 0 precedes the first ground-truth sample: trimmed.
    assert len(seq) == len(POINTS_CAM0) - 1
    assert seq.groundtruth is not None and seq.groundtruth.shape == (len(seq), 4, 4)
    cam0_from_rect = invert_se3(seq.rect_from_cam0)
    for t, T in zip(seq.timestamps, seq.groundtruth, strict=True):
        x = t - (seq.timestamps[0] - 0.05)
        expected = make_se3(np.eye(3), [x, 0, 0]) @ BODY_FROM_CAM0 @ cam0_from_rect
        np.testing.assert_allclose(T, expected, atol=1e-6)
    untrimmed = EurocSequence(root, trim_to_groundtruth=False)
    assert len(untrimmed) == len(POINTS_CAM0) and untrimmed.groundtruth is None
    assert len(EurocSequence(root, max_frames=2)) == 2


def test_euroc_bad_inputs(tmp_path: Path) -> None:
    root = make_euroc(tmp_path / "ds", with_gt=False)
    yaml_path = root / "mav0" / "cam1" / "sensor.yaml"
    good = yaml_path.read_text()
    yaml_path.write_text(good.replace("intrinsics: [118.0", "intrinsics: [-118.0"))
    with pytest.raises(SequenceError, match="cam1/sensor.yaml: focal lengths must be positive"):
        open_sequence(root)
    yaml_path.write_text(good.replace("resolution: [160, 120]", "resolution: [160]"))
    with pytest.raises(SequenceError, match="resolution needs 2 numbers"):
        open_sequence(root)
    # cam1 left of cam0 -> negative rectified baseline.
    flipped = BODY_FROM_CAM0 @ invert_se3(CAM0_FROM_CAM1)
    yaml_path.write_text(sensor_yaml(flipped, K1, D1))
    with pytest.raises(SequenceError, match="not to the right"):
        open_sequence(root)
    yaml_path.unlink()
    with pytest.raises(SequenceError, match="unrecognised|sensor.yaml"):
        open_sequence(root)


def _last_row_off(T: np.ndarray) -> np.ndarray:
    T = T.copy()
    T[3, 3] = 2.0
    return T


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda T: T @ np.diag([1.01, 1.0, 1.0, 1.0]), "rotation is not orthonormal"),
        (lambda T: T @ np.diag([-1.0, 1.0, 1.0, 1.0]), "rotation is not orthonormal"),
        (_last_row_off, r"last row must be \[0, 0, 0, 1\]"),
    ],
    ids=["scaled", "mirrored", "last_row"],
)
def test_euroc_rejects_a_non_rigid_t_bs(
    tmp_path: Path, change: Callable[[np.ndarray], np.ndarray], needle: str
) -> None:
    root = make_euroc(tmp_path / "ds", with_gt=False)
    yaml_path = root / "mav0" / "cam1" / "sensor.yaml"
    yaml_path.write_text(sensor_yaml(change(BODY_FROM_CAM1), K1, D1))
    with pytest.raises(SequenceError, match=f"cam1/sensor.yaml: T_BS {needle}"):
        open_sequence(root)


def test_euroc_missing_listed_image(tmp_path: Path) -> None:
    root = make_euroc(tmp_path / "ds", with_gt=False)
    victim = sorted((root / "mav0" / "cam0" / "data").iterdir())[1]
    victim.unlink()
    with pytest.raises(SequenceError, match=f"{victim.name}: image file listed in data.csv"):
        open_sequence(root)


# --------------------------------------------------------------------------- real data


@pytest.mark.data
def test_real_kitti_seq_a() -> None:
    seq = open_sequence(shared_data_dir("kitti_seqA"))
    assert isinstance(seq, KittiSequence)
    assert len(seq) == 51
    assert (seq.camera.width, seq.camera.height) == (1226, 370)
    assert seq.camera.fx == pytest.approx(707.0912)
    assert seq.camera.baseline == pytest.approx(0.5372, abs=1e-3)
    np.testing.assert_allclose(seq.timestamps[:3], [0.0, 0.1, 0.2])
    assert seq.groundtruth is not None and seq.groundtruth.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.groundtruth[0], np.eye(4), atol=1e-9)
    assert seq.groundtruth[-1, 2, 3] > 50  # drives ~60 m forward
    last = seq.frame(50)
    assert last.left.shape == (370, 1226) and last.right.dtype == np.uint8
    assert len(open_sequence(shared_data_dir("kitti_seqA"), max_frames=5)) == 5


def test_nearest_timestamps_matches_unsorted_reference() -> None:
    reference = np.array([3.0, 1.0, 2.0, 10.0])
    rows, gap = nearest_timestamps(reference, [0.0, 1.4, 1.6, 2.5, 7.0, 12.0])
    np.testing.assert_array_equal(rows, [1, 1, 2, 2, 3, 3])  # a tie (2.5) takes the earlier time
    np.testing.assert_allclose(gap, [1.0, 0.4, 0.4, 0.5, 3.0, 2.0])
    rows, gap = nearest_timestamps([5.0], [4.0, 6.5])
    np.testing.assert_array_equal(rows, [0, 0])
    np.testing.assert_allclose(gap, [1.0, 1.5])
    with pytest.raises(ValueError, match="at least one"):
        nearest_timestamps([], [1.0])


def test_image_over_the_pixel_limit_names_the_file_and_its_size(tmp_path: Path) -> None:
    """OpenCV's pixel limit (OPENCV_IO_MAX_IMAGE_PIXELS, read once per process): a subprocess
    with a 1,000 px limit opens a 64x48 sequence; the error is ours, not OpenCV's source path."""
    import subprocess
    import sys

    root = make_folder(tmp_path / "s")
    code = "from vslam.io import open_sequence; import sys; open_sequence(sys.argv[1])"
    proc = subprocess.run(
        [sys.executable, "-c", code, str(root)],
        capture_output=True,
        text=True,
        timeout=60,
        env=os.environ | {"OPENCV_IO_MAX_IMAGE_PIXELS": "1000"},
    )
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last == (
        f"vslam.io.errors.SequenceError: {root}/left/000000.png: image of 64x48 px "
        "(0.00307 megapixels) is over the decoding limit of 0.001 megapixels"
    ), proc.stderr
    assert ".cpp" not in proc.stderr and "Assertion failed" not in proc.stderr
