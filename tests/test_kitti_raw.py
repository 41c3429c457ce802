"""Tests of the KITTI raw (synced + rectified) reader, vslam.io.kitti_raw.

The real recording `../shared/data/kitti_raw_0001` is read as it is; every bad input is a small
copy of the layout written to tmp_path (real PNGs, a real calib_cam_to_cam.txt).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import require_data
from kitti_raw_helpers import (
    BASELINE,
    CX,
    CY,
    FX,
    PERIOD_NS,
    T0,
    H,
    W,
    make_raw,
    projection,
    raises_naming,
    set_calib,
    set_stamp,
    stamp_line,
)
from typer.testing import CliRunner

from vslam.cli import app
from vslam.config import layout_preset
from vslam.io import (
    KittiRawSequence,
    detect_layout,
    open_sequence,
    read_kitti,
    read_ply,
    read_tum,
    validate,
)

runner = CliRunner()


# --------------------------------------------------------------------------- good input
def test_small_drive_is_read(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive", n=5)
    assert detect_layout(root) == "kitti_raw"
    assert layout_preset("kitti_raw") == "kitti"
    seq = open_sequence(root)
    assert isinstance(seq, KittiRawSequence) and seq.layout == "kitti_raw"
    assert len(seq) == 5 and seq.groundtruth is None
    cam = seq.camera
    assert (cam.width, cam.height) == (W, H)
    assert (cam.left.fx, cam.left.fy, cam.left.cx, cam.left.cy) == pytest.approx((FX, FX, CX, CY))
    assert cam.baseline == pytest.approx(BASELINE)
    np.testing.assert_allclose(seq.timestamps, np.arange(5) * PERIOD_NS / 1e9, rtol=0, atol=1e-12)
    frame = seq.frame(4)
    expected = cv2.imread(str(root / "image_01" / "data" / "0000000004.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(frame.right, expected)
    assert validate(seq) == 5
    assert len(open_sequence(root, max_frames=2)) == 2


def test_calibration_in_the_date_folder(tmp_path: Path) -> None:
    """The KITTI download keeps calib_cam_to_cam.txt one level up, beside the drive folders."""
    root = make_raw(tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync")
    (root / "calib_cam_to_cam.txt").rename(root.parent / "calib_cam_to_cam.txt")
    assert detect_layout(root) == "kitti_raw"
    assert open_sequence(root).camera.baseline == pytest.approx(BASELINE)
    set_calib(root, P_rect_00=None)  # a file in the drive folder comes first
    with raises_naming(root / "calib_cam_to_cam.txt", "missing P_rect_00"):
        KittiRawSequence(root)


def test_nanoseconds_are_kept(tmp_path: Path) -> None:
    """Stamps one nanosecond apart stay apart (a float of the absolute time would merge them)."""
    root = make_raw(tmp_path / "drive", n=3)
    for cam in ("image_00", "image_01"):
        lines = [stamp_line(T0 + np.timedelta64(k, "ns")) for k in (0, 1, 3)]
        (root / cam / "timestamps.txt").write_text("\n".join(lines) + "\n")
    seq = KittiRawSequence(root)
    np.testing.assert_array_equal(seq.timestamps, [0.0, 1e-9, 3e-9])


def test_service_upload_detection(tmp_path: Path) -> None:
    """The service finds the layout inside a zip's single top-level folder and validates it."""
    from server.uploads import locate_sequence, open_and_validate

    dest = tmp_path / "extracted"
    make_raw(dest / "2011_09_26_drive_0001_sync", n=3)
    root, layout = locate_sequence(dest)
    assert root.name == "2011_09_26_drive_0001_sync" and layout == "kitti_raw"
    assert open_and_validate(root, max_frames=None) == (3, False)


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("remove", "fragment"),
    [
        ("image_00/data", "left image folder is missing"),
        ("image_01/data", "right image folder is missing"),
        ("image_00/timestamps.txt", "timestamps file is missing"),
        ("image_01/timestamps.txt", "timestamps file is missing"),
        ("calib_cam_to_cam.txt", "calibration file is missing"),
    ],
)
def test_missing_parts_are_named(tmp_path: Path, remove: str, fragment: str) -> None:
    root = make_raw(tmp_path / "drive")
    target = root / remove
    if target.is_dir():
        for f in target.iterdir():
            f.unlink()
        target.rmdir()
    else:
        target.unlink()
    assert detect_layout(root) == "kitti_raw"  # a broken drive is still recognised as one
    with raises_naming(target, fragment):
        open_sequence(root)


def test_empty_image_folder(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive")
    for f in (root / "image_01" / "data").iterdir():
        f.unlink()
    with raises_naming(root / "image_01" / "data", "right image folder is empty"):
        KittiRawSequence(root)


def test_image_count_and_name_mismatch(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "a")
    (root / "image_01" / "data" / "0000000003.png").unlink()
    with raises_naming(root, "count mismatch", "4 in image_00/data/", "3 in image_01/data/"):
        KittiRawSequence(root)
    root = make_raw(tmp_path / "b")
    right = root / "image_01" / "data"
    (right / "0000000002.png").rename(right / "0000000009.png")
    with raises_naming(root, "same file names", "0000000002.png vs 0000000003.png"):
        KittiRawSequence(root)


@pytest.mark.parametrize("cam", ["image_00", "image_01"])
def test_timestamp_count_mismatch(tmp_path: Path, cam: str) -> None:
    root = make_raw(tmp_path / "drive")
    path = root / cam / "timestamps.txt"
    path.write_text("\n".join(path.read_text().splitlines()[:3]) + "\n")
    with raises_naming(path, "3 timestamps for 4 images"):
        KittiRawSequence(root)


@pytest.mark.parametrize(
    "text",
    [
        "garbage",
        "2011-09-26",  # a bare date (numpy alone would take it as midnight)
        "NaT",
        "2011-09-26T13:02:26.070920448",  # ISO, not the KITTI format
        "2011-13-26 13:02:26.070920448",  # month 13
        "2011-09-26 13:02:26.0709204481",  # ten fraction digits
        "1317042146.070920448",  # unix seconds
    ],
)
def test_unparsable_timestamp_names_file_and_line(tmp_path: Path, text: str) -> None:
    root = make_raw(tmp_path / "drive")
    path = set_stamp(root, "image_01", 1, text)
    with raises_naming(f"{path} line 2", repr(text)):
        KittiRawSequence(root)


def test_blank_timestamps_file(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive")
    path = root / "image_00" / "timestamps.txt"
    path.write_text("\n\n")
    with raises_naming(path, "timestamps file is empty"):
        KittiRawSequence(root)


@pytest.mark.parametrize("delta_ns", [0, -5_000_000])
def test_non_increasing_timestamps(tmp_path: Path, delta_ns: int) -> None:
    """Stamp 3 equal to, or 5 ms before, stamp 2."""
    root = make_raw(tmp_path / "drive")
    path = set_stamp(
        root, "image_00", 2, stamp_line(T0 + np.timedelta64(PERIOD_NS + delta_ns, "ns"))
    )
    with raises_naming(path, "strictly increasing", "stamp 3", "stamp 2"):
        KittiRawSequence(root)


def test_unsynchronised_cameras(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive")
    late = T0 + np.timedelta64(2 * PERIOD_NS + 60_000_000, "ns")  # 60 ms late, period 103 ms
    path = set_stamp(root, "image_01", 2, stamp_line(late))
    with raises_naming(path, "stamp 3", "60.0 ms", "not synchronised"):
        KittiRawSequence(root)


@pytest.mark.parametrize("key", ["P_rect_00", "P_rect_01", "S_rect_00"])
def test_missing_calibration_key(tmp_path: Path, key: str) -> None:
    root = make_raw(tmp_path / "drive")
    set_calib(root, **{key: None})
    with raises_naming(root / "calib_cam_to_cam.txt", f"missing {key}", "found keys"):
        KittiRawSequence(root)


@pytest.mark.parametrize(
    ("changes", "fragments"),
    [
        ({"P_rect_01": projection()[:11]}, ("line 8", "P_rect_01 needs 12 numbers, got 11")),
        ({"P_rect_00": "7.2e2 0 x 0 0 7.2e2 1 0 0 0 1 0"}, ("line 6", "cannot parse number 'x'")),
        ({"P_rect_00": "7.2e2 0 nan 0 0 7.2e2 1 0 0 0 1 0"}, ("line 6", "not finite")),
        ({"S_rect_00": [64.0]}, ("S_rect_00 needs 2 numbers, got 1",)),
        ({"S_rect_00": [64.5, 48.0]}, ("S_rect_00 must be a positive whole",)),
        ({"S_rect_00": [0.0, 48.0]}, ("S_rect_00 must be a positive whole",)),
        ({"P_rect_01": projection(+BASELINE * FX)}, ("baseline",)),  # right camera on the left
        ({"P_rect_01": projection(-BASELINE * FX, cx=CX + 3)}, ("P_rect_00 and P_rect_01", "cx")),
        ({"P_rect_00": projection(fx=-FX)}, ("focal lengths must be positive", "P_rect_00 fx")),
        (
            {"P_rect_00": projection(fx=1e6), "P_rect_01": projection(-BASELINE * 1e6, fx=1e6)},
            ("fx",),
        ),
        ({"P_rect_00": projection(cx=500.0), "P_rect_01": projection(-30.0, cx=500.0)}, ("cx",)),
        ({"P_rect_01": projection(-1e-6 * FX)}, ("baseline",)),  # 1 micrometre
    ],
)
def test_bad_calibration_names_the_file(
    tmp_path: Path, changes: dict[str, list[float] | str], fragments: tuple[str, ...]
) -> None:
    root = make_raw(tmp_path / "drive")
    set_calib(root, **changes)
    with raises_naming(root / "calib_cam_to_cam.txt", *fragments):
        KittiRawSequence(root)


def test_rectified_size_differs_from_the_images(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive")
    set_calib(root, S_rect_00=[80.0, 48.0])
    image = root / "image_00" / "data" / "0000000000.png"
    with raises_naming(image, "64x48 differs from the expected 80x48", "S_rect_00"):
        KittiRawSequence(root)


def test_corrupt_later_image_is_found_by_validate(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive")
    bad = root / "image_01" / "data" / "0000000002.png"
    bad.write_bytes(b"not a png")
    seq = KittiRawSequence(root)  # frame 0 is fine: the open-time check passes
    with raises_naming(bad, "unreadable or corrupt image"):
        validate(seq)


def test_cli_fails_cleanly_on_a_bad_drive(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive")
    set_calib(root, P_rect_01=None)
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(root), "--out", str(out), "--no-progress"])
    assert result.exit_code != 0
    assert "error:" in result.stderr and "missing P_rect_01" in result.stderr
    assert "Traceback" not in result.output
    assert not (out / "summary.json").exists()


# --------------------------------------------------------------------------- real data
@pytest.mark.data
def test_real_kitti_raw_0001() -> None:
    root = require_data("kitti_raw_0001")
    assert detect_layout(root) == "kitti_raw"
    seq = open_sequence(root)
    assert isinstance(seq, KittiRawSequence)
    assert len(seq) == 108
    assert (seq.camera.width, seq.camera.height) == (1242, 375)
    assert seq.camera.left.fy == pytest.approx(721.5377)
    assert (seq.camera.left.cx, seq.camera.left.cy) == pytest.approx((609.5593, 172.854))
    assert seq.camera.baseline == pytest.approx(0.537, abs=1e-3)
    assert seq.groundtruth is None
    ts = seq.timestamps
    assert ts[0] == 0.0 and (np.diff(ts) > 0).all()
    assert 0.095 < np.diff(ts).min() and np.diff(ts).max() < 0.11  # ~10 Hz
    assert ts[-1] == pytest.approx(
        11.037084672, abs=1e-9
    )  # 13:02:37.004875264 - 13:02:25.967790592
    frame = seq.frame(107)
    assert frame.left.shape == (375, 1242) and frame.right.dtype == np.uint8
    assert validate(seq) == 108


@pytest.mark.data
def test_cli_run_on_kitti_raw_0001(tmp_path: Path) -> None:
    root = require_data("kitti_raw_0001")
    out = tmp_path / "raw"
    result = runner.invoke(
        app,
        ["run", str(root), "--out", str(out), "--no-progress", "--max-frames", "10"],
        catch_exceptions=False,
    )
    assert result.exit_code == 0, result.output
    assert "kitti_raw layout, 10 frames, preset kitti" in result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["layout"] == "kitti_raw" and summary["preset"] == "kitti"
    assert summary["frames"] == 10 and summary["complete"] is True
    assert summary["lost_frames"] == []
    assert "evaluation" not in summary  # no ground truth
    traj = read_tum(out / "trajectory_tum.txt")
    assert traj.poses.shape == (10, 4, 4)
    np.testing.assert_allclose(traj.timestamps, open_sequence(root).timestamps[:10], atol=1e-6)
    assert read_kitti(out / "trajectory_kitti.txt").shape == (10, 4, 4)
    forward = traj.poses[-1, 2, 3] - traj.poses[0, 2, 3]
    assert forward > 1.0, f"the car drives forward; the estimate moved {forward:.2f} m along z"
    points, colors = read_ply(out / "map.ply")
    assert points.shape[0] > 100 and colors is not None
