"""Tests of the KITTI raw oxts (GPS/IMU) ground truth of vslam.io.kitti_raw.

A known drive is turned into oxts packets by inverting the devkit's formulas here (Mercator
east/north back to latitude/longitude, Euler angles chosen directly), written beside a tiny
drive, and the reader must give the path back in the left camera's axes. The extrinsics chain is
also checked on the real calibration files of ../shared/data/kitti_raw_0001 (read in place).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import require_data
from kitti_raw_helpers import PERIOD_NS, T0, make_raw, raises_naming, set_calib, stamp_line

from vslam.io import KittiRawSequence, open_sequence
from vslam.io.kitti_raw import EARTH_RADIUS_M, OXTS_FIELDS, read_rigid_calib

LAT0, LON0, ALT0 = 49.011212804408, 8.4228850417969, 112.83
#: cam_from_imu axes of the KITTI rig: camera x right = -IMU y (left), y down = -IMU z (up),
#: z forward = IMU x (forward).
CAM_FROM_IMU_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def drive(n: int, turn: float = 0.0, heading0: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """A car path in the local east-north-up frame: (n, 6) roll, pitch, yaw, east, north, up.

    1.2 m per frame along the IMU's x axis, heading `heading0` + i * `turn` radians, a gentle
    roll and pitch wobble (so all three angles matter) and a slow climb.
    """
    rng = np.random.default_rng(7)
    angles = np.zeros((n, 3))
    angles[:, 0] = 0.02 * np.sin(np.arange(n) / 3.0) + 0.002 * rng.standard_normal(n)
    angles[:, 1] = 0.015 * np.cos(np.arange(n) / 4.0)
    angles[:, 2] = heading0 + turn * np.arange(n)
    positions = np.zeros((n, 3))
    for i in range(1, n):
        R = rot("z", angles[i - 1, 2]) @ rot("y", angles[i - 1, 1]) @ rot("x", angles[i - 1, 0])
        positions[i] = positions[i - 1] + R @ np.array([1.2, 0.0, 0.0])
    return angles, positions


def packets_for(angles: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(n, 30) oxts packets of a drive: the inverse Mercator projection at the first latitude."""
    scale = math.cos(math.radians(LAT0))
    mx0 = scale * LON0 * math.pi * EARTH_RADIUS_M / 180.0
    my0 = scale * EARTH_RADIUS_M * math.log(math.tan((90.0 + LAT0) * math.pi / 360.0))
    mx, my = mx0 + positions[:, 0], my0 + positions[:, 1]
    out = np.zeros((len(angles), OXTS_FIELDS))
    out[:, 0] = 360.0 / math.pi * np.arctan(np.exp(my / (scale * EARTH_RADIUS_M))) - 90.0
    out[:, 1] = mx * 180.0 / (scale * math.pi * EARTH_RADIUS_M)
    out[:, 2] = ALT0 + positions[:, 2]
    out[:, 3:6] = angles
    out[:, 25:] = [4, 10, 5, 5, 6]  # navstat, numsats, posmode, velmode, orimode
    assert out[0, 0] == pytest.approx(LAT0, abs=1e-12)  # the scale is the first latitude's
    return out


def write_oxts(root: Path, packets: np.ndarray, lag_ns: int = 4_000_000) -> None:
    """oxts/data/<i>.txt (one line, %.14g) and oxts/timestamps.txt `lag_ns` after the images."""
    data = root / "oxts" / "data"
    data.mkdir(parents=True, exist_ok=True)
    for i, p in enumerate(packets):
        (data / f"{i:010d}.txt").write_text(" ".join(f"{v:.14g}" for v in p) + "\n")
    stamps = T0 + np.arange(len(packets)) * np.timedelta64(PERIOD_NS, "ns")
    text = "\n".join(stamp_line(t + np.timedelta64(lag_ns, "ns")) for t in stamps)
    (root / "oxts" / "timestamps.txt").write_text(text + "\n")


def rigid_text(R: np.ndarray, T: np.ndarray) -> str:
    nums = lambda a: " ".join(f"{v:.7e}" for v in np.ravel(a))  # noqa: E731
    return f"calib_time: 15-Mar-2012 11:37:16\nR: {nums(R)}\nT: {nums(T)}\n"


def make_oxts_drive(
    root: Path, n: int = 6, turn: float = 0.0, cam_from_imu_rot: np.ndarray | None = None
) -> tuple[Path, np.ndarray, np.ndarray]:
    """A tiny drive with oxts/ and extrinsics: velo_from_imu a pure 0.8 m offset, cam from velo
    the rig's axes (or `cam_from_imu_rot`), R_rect_00 the identity. Returns (root, angles,
    positions)."""
    make_raw(root, n=n)
    angles, positions = drive(n, turn)
    write_oxts(root, packets_for(angles, positions))
    R = CAM_FROM_IMU_AXES if cam_from_imu_rot is None else cam_from_imu_rot
    (root / "calib_imu_to_velo.txt").write_text(rigid_text(np.eye(3), [-0.8, 0.0, -0.8]))
    (root / "calib_velo_to_cam.txt").write_text(rigid_text(R, [0.0, -0.08, -0.27]))
    set_calib(root, R_rect_00=list(np.eye(3).ravel()))
    return root, angles, positions


def expected_world_from_cam0(
    angles: np.ndarray, positions: np.ndarray, cam_from_imu: np.ndarray
) -> np.ndarray:
    """The camera path of a drive, by hand: each camera's pose in the local frame, then
    relative to the first camera."""
    out = []
    for (roll, pitch, yaw), p in zip(angles, positions, strict=True):
        local_from_imu = np.eye(4)
        local_from_imu[:3, :3] = rot("z", yaw) @ rot("y", pitch) @ rot("x", roll)
        local_from_imu[:3, 3] = p
        out.append(local_from_imu @ np.linalg.inv(cam_from_imu))
    return np.linalg.inv(out[0]) @ np.array(out)


def rig_cam_from_imu() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = CAM_FROM_IMU_AXES
    T[:3, 3] = CAM_FROM_IMU_AXES @ [-0.8, 0.0, -0.8] + [0.0, -0.08, -0.27]
    return T


# --------------------------------------------------------------------------- good input
def test_straight_drive_is_forward_in_the_camera(tmp_path: Path) -> None:
    """A level drive along the heading is +z in the camera, whatever the compass heading."""
    root = make_raw(tmp_path / "drive", n=5)
    angles = np.zeros((5, 3))
    angles[:, 2] = 2.1  # heading: south-west-ish
    forward = np.array([math.cos(2.1), math.sin(2.1), 0.0])
    positions = np.arange(5)[:, None] * 1.5 * forward
    write_oxts(root, packets_for(angles, positions))
    (root / "calib_imu_to_velo.txt").write_text(rigid_text(np.eye(3), np.zeros(3)))
    (root / "calib_velo_to_cam.txt").write_text(rigid_text(CAM_FROM_IMU_AXES, np.zeros(3)))
    set_calib(root, R_rect_00=list(np.eye(3).ravel()))
    gt = open_sequence(root).groundtruth
    assert gt is not None and gt.shape == (5, 4, 4)
    np.testing.assert_allclose(gt[:, :3, :3], np.tile(np.eye(3), (5, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(gt[:, :3, 3], np.arange(5)[:, None] * [0.0, 0.0, 1.5], atol=1e-3)


def test_turning_drive_is_recovered_to_a_millimetre(tmp_path: Path) -> None:
    """A left turn with roll, pitch and a climb: positions to 1 mm, rotations to 1e-6."""
    root, angles, positions = make_oxts_drive(tmp_path / "drive", n=12, turn=0.12)
    seq = KittiRawSequence(root)
    gt = seq.groundtruth
    assert gt is not None
    expected = expected_world_from_cam0(angles, positions, rig_cam_from_imu())
    np.testing.assert_allclose(gt[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(gt[:, :3, 3], expected[:, :3, 3], rtol=0, atol=1e-3)
    np.testing.assert_allclose(gt[:, :3, :3], expected[:, :3, :3], rtol=0, atol=1e-6)
    # a left turn goes to the camera's -x and turns its view to -x
    assert gt[-1, 0, 3] < -3.0 and gt[-1, 0, 2] < -0.5
    # the IMU (not the camera, 1 m ahead of it on the lever arm) drove 1.2 m per frame
    imu = (gt @ rig_cam_from_imu())[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(np.diff(imu, axis=0), axis=1), 1.2, atol=1e-3)
    assert len(open_sequence(root, max_frames=4).groundtruth) == 4


def test_wrong_axes_would_be_seen(tmp_path: Path) -> None:
    """The check can fail: a camera mounted looking left gives a different path."""
    root, angles, positions = make_oxts_drive(
        tmp_path / "drive", n=8, turn=0.1, cam_from_imu_rot=CAM_FROM_IMU_AXES @ rot("z", 1.0)
    )
    gt = KittiRawSequence(root).groundtruth
    expected = expected_world_from_cam0(angles, positions, rig_cam_from_imu())
    assert np.abs(gt[:, :3, 3] - expected[:, :3, 3]).max() > 1.0


def test_extrinsics_in_the_date_folder(tmp_path: Path) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync")
    for name in ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt"):
        (root / name).rename(root.parent / name)
    assert KittiRawSequence(root).groundtruth is not None


# --------------------------------------------------------------------------- bad input
def oxts_file(root: Path, i: int) -> Path:
    return root / "oxts" / "data" / f"{i:010d}.txt"


def rewrite_field(root: Path, i: int, column: int, text: str) -> Path:
    path = oxts_file(root, i)
    fields = path.read_text().split()
    fields[column] = text
    path.write_text(" ".join(fields) + "\n")
    return path


def test_wrong_column_count(tmp_path: Path) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "drive")
    path = oxts_file(root, 2)
    path.write_text(" ".join(path.read_text().split()[:29]) + "\n")
    with raises_naming(f"{path} line 1", "30 numbers, got 29"):
        KittiRawSequence(root)


@pytest.mark.parametrize(("column", "text"), [(0, "nan"), (5, "NaN"), (12, "inf"), (3, "x1")])
def test_non_numbers(tmp_path: Path, column: int, text: str) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "drive")
    path = rewrite_field(root, 3, column, text)
    with raises_naming(f"{path} line 1", repr(text)):
        KittiRawSequence(root)


@pytest.mark.parametrize(("column", "value"), [(0, "90.0"), (0, "-123.5"), (1, "181.0")])
def test_latitude_longitude_out_of_range(tmp_path: Path, column: int, value: str) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "drive")
    path = rewrite_field(root, 1, column, value)
    with raises_naming(f"{path} line 1", "out of range"):
        KittiRawSequence(root)


def test_two_lines_in_a_packet_file(tmp_path: Path) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "drive")
    path = oxts_file(root, 0)
    path.write_text(path.read_text() * 2)
    with raises_naming(path, "one line, found 2"):
        KittiRawSequence(root)


def test_packet_count_and_name_mismatch(tmp_path: Path) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "a")
    oxts_file(root, 5).unlink()
    with raises_naming(root / "oxts" / "data", "5 oxts files for 6 images"):
        KittiRawSequence(root)
    root, _, _ = make_oxts_drive(tmp_path / "b")
    oxts_file(root, 4).rename(root / "oxts" / "data" / "0000000009.txt")
    with raises_naming(oxts_file(root, 4), "oxts file is missing"):
        KittiRawSequence(root)


def test_empty_or_missing_data_folder(tmp_path: Path) -> None:
    root = make_raw(tmp_path / "drive")
    (root / "oxts").mkdir()
    with raises_naming(root / "oxts" / "data", "oxts data folder is missing"):
        KittiRawSequence(root)
    (root / "oxts" / "data").mkdir()
    with raises_naming(root / "oxts" / "data", "0 oxts files for 4 images"):
        KittiRawSequence(root)


def test_oxts_timestamps(tmp_path: Path) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "drive")
    stamps = root / "oxts" / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    stamps.write_text("\n".join(lines[:5]) + "\n")
    with raises_naming(stamps, "5 timestamps for 6 oxts packets"):
        KittiRawSequence(root)
    late = T0 + np.timedelta64(3 * PERIOD_NS + 70_000_000, "ns")
    stamps.write_text("\n".join([*lines[:3], stamp_line(late), *lines[4:]]) + "\n")
    with raises_naming(stamps, "stamp 4", "70.0 ms", "not synchronised"):
        KittiRawSequence(root)
    stamps.unlink()
    with raises_naming(stamps, "timestamps file is missing"):
        KittiRawSequence(root)


@pytest.mark.parametrize(
    ("name", "text", "fragments"),
    [
        ("calib_imu_to_velo.txt", None, ("calibration file is missing",)),
        ("calib_velo_to_cam.txt", None, ("calibration file is missing",)),
        ("calib_imu_to_velo.txt", "R: 1 0 0 0 1 0 0 0 1\n", ("missing T",)),
        ("calib_velo_to_cam.txt", "R: 1 0 0 0 1 0 0 0\nT: 0 0 0\n", ("line 1", "R needs 9")),
        ("calib_velo_to_cam.txt", "R: 1 0 0 0 1 0 0 0 1\nT: 0 nan 0\n", ("line 2", "finite")),
        ("calib_velo_to_cam.txt", "R: 1 0 0 0 1 0 0 0 2\nT: 0 0 0\n", ("R is not a rotation",)),
        ("calib_imu_to_velo.txt", "R: 1 0 0 0 1 0 0 0 -1\nT: 0 0 0\n", ("det -1",)),
    ],
)
def test_bad_extrinsics(
    tmp_path: Path, name: str, text: str | None, fragments: tuple[str, ...]
) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "drive")
    if text is None:
        (root / name).unlink()
    else:
        (root / name).write_text(text)
    with raises_naming(root / name, *fragments):
        KittiRawSequence(root)


def test_missing_or_bad_rectifying_rotation(tmp_path: Path) -> None:
    root, _, _ = make_oxts_drive(tmp_path / "drive")
    set_calib(root)
    with raises_naming(root / "calib_cam_to_cam.txt", "missing R_rect_00", "oxts"):
        KittiRawSequence(root)
    set_calib(root, R_rect_00=[1.0, 0, 0, 0, 1, 0])
    with raises_naming(root / "calib_cam_to_cam.txt", "R_rect_00 needs 9 numbers, got 6"):
        KittiRawSequence(root)


# --------------------------------------------------------------------------- real calibration
@pytest.mark.data
def test_real_extrinsics_of_kitti_raw_0001(tmp_path: Path) -> None:
    """kitti_raw_0001's calibration chain: the camera looks along the IMU's x (forward), its y
    is the IMU's down, and a synthetic drive through it comes back through the same chain."""
    data = require_data("kitti_raw_0001")
    root = make_raw(tmp_path / "drive", n=10)
    for name in ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt"):
        (root / name).symlink_to(data / name)
    rect_line = next(
        line
        for line in (data / "calib_cam_to_cam.txt").read_text().splitlines()
        if line.startswith("R_rect_00:")
    )
    R_rect = np.array([float(v) for v in rect_line.split(":")[1].split()]).reshape(3, 3)
    set_calib(root, R_rect_00=list(R_rect.ravel()))

    velo_from_imu = read_rigid_calib(data / "calib_imu_to_velo.txt")
    cam_unrect_from_velo = read_rigid_calib(data / "calib_velo_to_cam.txt")
    cam_from_imu = np.eye(4)
    cam_from_imu[:3, :3] = R_rect
    cam_from_imu = cam_from_imu @ cam_unrect_from_velo @ velo_from_imu
    R = cam_from_imu[:3, :3]
    assert R @ [1.0, 0, 0] == pytest.approx([0, 0, 1], abs=0.03)  # forward
    assert R @ [0, 1.0, 0] == pytest.approx([-1, 0, 0], abs=0.03)  # left is -x
    assert R @ [0, 0, 1.0] == pytest.approx([0, -1, 0], abs=0.03)  # up is -y
    # the IMU sits behind the camera, about 0.9 m down the car and 0.3 m to one side
    imu_in_cam = np.linalg.inv(cam_from_imu)[:3, 3]
    assert 0.5 < np.linalg.norm(imu_in_cam) < 2.0

    angles, positions = drive(10, turn=0.08)
    write_oxts(root, packets_for(angles, positions))
    gt = KittiRawSequence(root).groundtruth
    expected = expected_world_from_cam0(angles, positions, cam_from_imu)
    np.testing.assert_allclose(gt[:, :3, 3], expected[:, :3, 3], rtol=0, atol=1e-3)
    np.testing.assert_allclose(gt[:, :3, :3], expected[:, :3, :3], rtol=0, atol=1e-5)
    assert gt[-1, 2, 3] > 8.0  # mostly forward
