"""KITTI raw recordings in the "synced + rectified" export (one `<date>_drive_<nnnn>_sync` folder).

Layout:
    image_00/data/*.png      left (grey camera 0) rectified images, one per frame
    image_01/data/*.png      right (grey camera 1), the same file names
    image_0?/timestamps.txt  one `YYYY-MM-DD hh:mm:ss.nnnnnnnnn` per frame (local time, ~10 Hz)
    calib_cam_to_cam.txt     in the drive folder or, as the KITTI download has it, in the date
                             folder above it; `key: numbers` lines. The rectified projections
                             `P_rect_00` and `P_rect_01` (row-major 3x4) and the rectified size
                             `S_rect_00` (width height) are read, the raw K_/D_/R_/T_ ignored.
    oxts/data/*.txt          optional GPS/IMU packets, one file per frame with the image's name
                             stem, one line of 30 numbers (lat, lon in degrees, alt in metres,
                             roll, pitch, yaw in radians, then velocities, accelerations, rates,
                             accuracies and 5 status integers); `oxts/timestamps.txt` as above.
    calib_imu_to_velo.txt    `R:` (9) and `T:` (3) of velo_from_imu, and calib_velo_to_cam.txt
    calib_velo_to_cam.txt    those of cam0unrect_from_velo; read only with oxts/, from the drive
                             folder or the one above, like calib_cam_to_cam.txt.

Timestamps become seconds since the first left frame, computed in integer nanoseconds.

With oxts/ the ground truth is the KITTI raw devkit's (`convertOxtsToPose.m`, pykitti's
`load_oxts_packets_and_poses`): a Mercator projection scaled by the cosine of the first latitude
gives the metric IMU position, Rz(yaw) Ry(pitch) Rx(roll) its orientation, and every IMU pose is
taken relative to the first one. It is then expressed in the rectified left camera,
cam0_from_imu = R_rect_00 cam0unrect_from_velo velo_from_imu, so that
world_from_cam0[i] = cam0_from_imu first_imu_from_imu[i] imu_from_cam0 is the identity at frame 0
and the world has the camera's axes (x right, y down, z forward).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from vslam.geometry.se3 import invert_se3, make_se3
from vslam.io.base import ImageStereoSequence, list_images, parse_float
from vslam.io.errors import SequenceError
from vslam.io.kitti import (
    CalibLine,
    calib_numbers,
    read_calib_lines,
    stereo_camera_from_projections,
)
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

LEFT_DIR, RIGHT_DIR = "image_00", "image_01"
CALIB_FILE = "calib_cam_to_cam.txt"
TIMESTAMPS_FILE = "timestamps.txt"
#: Calibration keys read: the rectified projections of cameras 00 and 01, the rectified size.
P_LEFT, P_RIGHT, SIZE_KEY = "P_rect_00", "P_rect_01", "S_rect_00"
#: The rectifying rotation of camera 00 (read only with oxts/).
RECT_KEY = "R_rect_00"
OXTS_DIR = "oxts"
IMU_TO_VELO_FILE, VELO_TO_CAM_FILE = "calib_imu_to_velo.txt", "calib_velo_to_cam.txt"
#: Numbers per oxts packet (KITTI raw devkit dataformat.txt).
OXTS_FIELDS = 30
#: The devkit's earth radius (WGS84 equatorial), metres.
EARTH_RADIUS_M = 6378137.0

# The KITTI raw stamp format; numpy alone would also take a bare date or "NaT".
_STAMP = re.compile(r"\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}(\.\d{1,9})?")


def read_raw_timestamps(path: Path) -> np.ndarray:
    """(N,) datetime64[ns] stamps from a KITTI raw `timestamps.txt`, one per non-blank line.

    Raises:
        SequenceError: the file is missing, unreadable, empty, a line is not a
            `YYYY-MM-DD hh:mm:ss[.fraction]` stamp, or the stamps are not strictly increasing.
    """
    if not path.is_file():
        raise SequenceError(f"{path}: timestamps file is missing")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SequenceError(f"{path}: cannot read timestamps file ({exc})") from exc
    stamps: list[np.datetime64] = []
    for lineno, raw in enumerate(lines, start=1):
        text = raw.strip()
        if not text:
            continue
        if not _STAMP.fullmatch(text):
            raise SequenceError(
                f"{path} line {lineno}: cannot parse timestamp {text!r} "
                "(expected YYYY-MM-DD hh:mm:ss.nnnnnnnnn)"
            )
        try:
            stamps.append(np.datetime64(text, "ns"))
        except ValueError as exc:  # well-formed but not a date, e.g. month 13
            raise SequenceError(
                f"{path} line {lineno}: invalid timestamp {text!r} ({exc})"
            ) from None
    if not stamps:
        raise SequenceError(f"{path}: timestamps file is empty")
    out = np.asarray(stamps, dtype="datetime64[ns]")
    steps = np.diff(out).astype(np.int64)
    if (steps <= 0).any():
        bad = int(np.argmax(steps <= 0)) + 1
        raise SequenceError(
            f"{path}: timestamps must be strictly increasing; stamp {bad + 1} ({out[bad]}) is not "
            f"after stamp {bad} ({out[bad - 1]})"
        )
    return out


def seconds_since(stamps: np.ndarray, origin: np.datetime64) -> FloatArray:
    """(N,) float64 seconds from `origin` to each datetime64[ns] stamp (exact integer ns first)."""
    return (stamps - origin).astype("timedelta64[ns]").astype(np.int64) / 1e9


# --------------------------------------------------------------------------- oxts ground truth
def mercator_scale(lat_deg: float) -> float:
    """The devkit's Mercator scale, cos(latitude), from the first packet's latitude (degrees)."""
    return float(np.cos(np.deg2rad(lat_deg)))


def lat_lon_to_mercator(lat_deg: np.ndarray, lon_deg: np.ndarray, scale: float) -> FloatArray:
    """(N, 2) metric Mercator (east, north) metres of (N,) latitudes and longitudes in degrees."""
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    mx = scale * lon * np.pi * EARTH_RADIUS_M / 180.0
    my = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    return np.stack([mx, my], axis=-1)


def euler_rotations(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> FloatArray:
    """(N, 3, 3) Rz(yaw) Ry(pitch) Rx(roll) of (N,) angles in radians (OXTS nav_from_imu)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    one, zero = np.ones_like(cr), np.zeros_like(cr)
    rx = np.stack([one, zero, zero, zero, cr, -sr, zero, sr, cr], -1).reshape(-1, 3, 3)
    ry = np.stack([cp, zero, sp, zero, one, zero, -sp, zero, cp], -1).reshape(-1, 3, 3)
    rz = np.stack([cy, -sy, zero, sy, cy, zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return rz @ ry @ rx


def first_imu_from_imu(packets: np.ndarray) -> FloatArray:
    """(N, 4, 4) IMU poses relative to the first one, from (N, >=6) oxts packets.

    The devkit's convertOxtsToPose: translation (Mercator east, north, altitude) with the scale
    of the first latitude, rotation Rz(yaw) Ry(pitch) Rx(roll), then inv(pose[0]) @ pose[i].
    Metres; axes of the first IMU frame (x forward, y left, z up).
    """
    arr = np.asarray(packets, dtype=np.float64)
    lat, lon, alt, roll, pitch, yaw = (arr[:, k] for k in range(6))
    east_north = lat_lon_to_mercator(lat, lon, mercator_scale(float(lat[0])))
    nav_from_imu = np.tile(np.eye(4), (len(arr), 1, 1))
    nav_from_imu[:, :3, :3] = euler_rotations(roll, pitch, yaw)
    nav_from_imu[:, :2, 3] = east_north
    nav_from_imu[:, 2, 3] = alt
    return invert_se3(nav_from_imu[0]) @ nav_from_imu


def read_rigid_calib(path: Path) -> FloatArray:
    """(4, 4) float64 transform from a KITTI `R:` (9, row-major) / `T:` (3, metres) calib file.

    Raises:
        SequenceError: the file is missing or unreadable, R or T is missing or malformed, or R is
            not a rotation to 1e-3 (the files store 7 digits).
    """
    keyed, _ = read_calib_lines(path)
    missing = [k for k in ("R", "T") if k not in keyed]
    if missing:
        raise SequenceError(f"{path}: missing {' and '.join(missing)} (found keys {sorted(keyed)})")
    R = calib_numbers(path, "R", *keyed["R"], 9).reshape(3, 3)
    T = calib_numbers(path, "T", *keyed["T"], 3)
    _check_rotation(R, path, "R")
    return make_se3(R, T)


def _check_rotation(R: FloatArray, path: Path, name: str) -> None:
    """SequenceError unless the (3, 3) `R` is a proper rotation to 1e-3."""
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > 1e-3 or det < 0:
        raise SequenceError(
            f"{path}: {name} is not a rotation (|R^T R - I| = {err:.2g}, det {det:.3f})"
        )


def cam0_from_imu(
    cam_calib: Path, rect_entry: CalibLine, imu_to_velo: Path, velo_to_cam: Path
) -> FloatArray:
    """(4, 4) rectified left camera from IMU: R_rect_00 @ cam0unrect_from_velo @ velo_from_imu.

    Args:
        cam_calib: calib_cam_to_cam.txt, for error messages; rect_entry: its R_rect_00 line.
        imu_to_velo, velo_to_cam: the two rigid calibration files.
    """
    R_rect = calib_numbers(cam_calib, RECT_KEY, *rect_entry, 9).reshape(3, 3)
    _check_rotation(R_rect, cam_calib, RECT_KEY)
    rect = make_se3(R_rect, np.zeros(3))
    return rect @ read_rigid_calib(velo_to_cam) @ read_rigid_calib(imu_to_velo)


def read_oxts_packets(folder: Path, stems: list[str]) -> FloatArray:
    """(N, 30) float64 oxts packets of `folder`/data/<stem>.txt, one file per image stem.

    Raises:
        SequenceError: the data folder is missing, the file count differs from the image count,
            a file is missing, unreadable, not exactly one line of 30 finite numbers, or has a
            latitude outside (-90, 90) or a longitude outside [-180, 180] degrees.
    """
    data = folder / "data"
    if not data.is_dir():
        raise SequenceError(f"{data}: oxts data folder is missing")
    files = sorted(p.name for p in data.iterdir() if p.suffix == ".txt")
    if len(files) != len(stems):
        raise SequenceError(
            f"{data}: {len(files)} oxts files for {len(stems)} images in {LEFT_DIR}/data/"
        )
    packets = np.empty((len(stems), OXTS_FIELDS))
    for i, stem in enumerate(stems):
        path = data / f"{stem}.txt"
        if not path.is_file():
            raise SequenceError(f"{path}: oxts file is missing (one per image of {LEFT_DIR}/data/)")
        try:
            lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
        except (OSError, UnicodeDecodeError) as exc:
            raise SequenceError(f"{path}: cannot read oxts file ({exc})") from exc
        if len(lines) != 1:
            raise SequenceError(f"{path}: an oxts file holds one line, found {len(lines)}")
        fields = lines[0].split()
        if len(fields) != OXTS_FIELDS:
            raise SequenceError(
                f"{path} line 1: an oxts packet has {OXTS_FIELDS} numbers, got {len(fields)}"
            )
        packets[i] = [parse_float(f, f"{path} line 1") for f in fields]
        lat, lon = packets[i, 0], packets[i, 1]
        if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0):
            raise SequenceError(
                f"{path} line 1: latitude {lat} / longitude {lon} out of range (degrees)"
            )
    return packets


class KittiRawSequence(ImageStereoSequence):
    """A KITTI raw synced + rectified drive folder (see module docstring).

    The ground truth comes from oxts/ when that folder is present, else there is none.

    Args:
        path: the drive folder (holding `image_00/`, `image_01/` and `calib_cam_to_cam.txt`,
            which may instead be in the folder above).
        max_frames: keep only the first `max_frames` frames.
    Raises:
        SequenceError: a missing folder or file, a count or name mismatch between the cameras
            or their timestamps, an unparsable or non-increasing timestamp, a missing or
            malformed calibration entry, an out-of-range calibration, and with oxts/ a bad
            packet, count, timestamp or IMU/velodyne calibration (the message names the file).
    """

    layout = "kitti_raw"

    def __init__(self, path: str | Path, max_frames: int | None = None) -> None:
        root = Path(path)
        if not root.is_dir():
            raise SequenceError(f"{root}: sequence folder is missing")
        left = list_images(root / LEFT_DIR / "data", "left")
        right = list_images(root / RIGHT_DIR / "data", "right")
        if len(left) != len(right):
            raise SequenceError(
                f"{root}: left/right image count mismatch: {len(left)} in {LEFT_DIR}/data/ vs "
                f"{len(right)} in {RIGHT_DIR}/data/"
            )
        pair = next(
            ((a.name, b.name) for a, b in zip(left, right, strict=True) if a.name != b.name), None
        )
        if pair is not None:
            raise SequenceError(
                f"{root}: {LEFT_DIR}/data/ and {RIGHT_DIR}/data/ must hold the same file names "
                f"(first difference: {pair[0]} vs {pair[1]})"
            )
        left_stamps = self._timestamps(root, len(left))
        timestamps = seconds_since(left_stamps, left_stamps[0])

        calib = _calib_path(root, CALIB_FILE)
        keyed, _ = read_calib_lines(calib)
        missing = [k for k in (P_LEFT, P_RIGHT, SIZE_KEY) if k not in keyed]
        if missing:
            raise SequenceError(
                f"{calib}: missing {' and '.join(missing)} (found keys {sorted(keyed)})"
            )
        P0, P1 = (calib_numbers(calib, k, *keyed[k], 12).reshape(3, 4) for k in (P_LEFT, P_RIGHT))
        size = calib_numbers(calib, SIZE_KEY, *keyed[SIZE_KEY], 2)
        if not (size == np.round(size)).all() or (size < 1).any():
            raise SequenceError(
                f"{calib}: {SIZE_KEY} must be a positive whole width and height, "
                f"got {size.tolist()}"
            )
        width, height = int(size[0]), int(size[1])
        camera = stereo_camera_from_projections(
            P0, P1, width, height, calib, names=(P_LEFT, P_RIGHT)
        )
        groundtruth = None
        if (root / OXTS_DIR).is_dir():
            groundtruth = self._oxts_groundtruth(root, left, left_stamps, calib, keyed)
        super().__init__(
            name=root.resolve().name,
            root=root,
            camera=camera,
            left_paths=left,
            right_paths=right,
            timestamps=timestamps,
            groundtruth=groundtruth,
            raw_size=(width, height),
            max_frames=max_frames,
            size_source=f"{SIZE_KEY} in {calib.name}",
        )

    @staticmethod
    def _oxts_groundtruth(
        root: Path,
        left: list[Path],
        left_stamps: np.ndarray,
        calib: Path,
        keyed: dict[str, CalibLine],
    ) -> FloatArray:
        """(N, 4, 4) world_from_cam0 from oxts/ (see the module docstring)."""
        folder = root / OXTS_DIR
        packets = read_oxts_packets(folder, [p.stem for p in left])
        stamps_path = folder / TIMESTAMPS_FILE
        stamps = read_raw_timestamps(stamps_path)
        if stamps.shape[0] != len(left):
            raise SequenceError(
                f"{stamps_path}: {stamps.shape[0]} timestamps for {len(left)} oxts packets"
            )
        timestamps = seconds_since(left_stamps, left_stamps[0])
        offset = np.abs(seconds_since(stamps, left_stamps[0]) - timestamps)
        if len(left) > 1:
            half_period = 0.5 * float(np.median(np.diff(timestamps)))
            worst = int(np.argmax(offset))
            if offset[worst] > half_period:
                raise SequenceError(
                    f"{stamps_path}: stamp {worst + 1} is {offset[worst] * 1e3:.1f} ms from the "
                    f"left image's, over half the frame period; oxts/ is not synchronised"
                )
        if RECT_KEY not in keyed:
            raise SequenceError(
                f"{calib}: missing {RECT_KEY}, needed for the oxts ground truth "
                f"(found keys {sorted(keyed)})"
            )
        cam_from_imu = cam0_from_imu(
            calib,
            keyed[RECT_KEY],
            _calib_path(root, IMU_TO_VELO_FILE),
            _calib_path(root, VELO_TO_CAM_FILE),
        )
        # np.linalg.inv as the devkit: the calibration rotations hold 7 digits, not exact ones
        world_from_cam0 = cam_from_imu @ first_imu_from_imu(packets) @ np.linalg.inv(cam_from_imu)
        logger.info(
            "%s: ground truth from %d oxts packets (%.1f m path)",
            root,
            len(packets),
            float(np.linalg.norm(np.diff(world_from_cam0[:, :3, 3], axis=0), axis=1).sum()),
        )
        return world_from_cam0

    @staticmethod
    def _timestamps(root: Path, frames: int) -> np.ndarray:
        """(frames,) datetime64[ns] left stamps, after checking both cameras' files agree."""
        stamps = {}
        for cam in (LEFT_DIR, RIGHT_DIR):
            path = root / cam / TIMESTAMPS_FILE
            stamps[cam] = read_raw_timestamps(path)
            if stamps[cam].shape[0] != frames:
                raise SequenceError(
                    f"{path}: {stamps[cam].shape[0]} timestamps for {frames} images in {cam}/data/"
                )
        left, right = stamps[LEFT_DIR], stamps[RIGHT_DIR]
        offset = np.abs(seconds_since(right, left[0]) - seconds_since(left, left[0]))
        if frames > 1:
            half_period = 0.5 * float(np.median(np.diff(seconds_since(left, left[0]))))
            worst = int(np.argmax(offset))
            if offset[worst] > half_period:
                raise SequenceError(
                    f"{root / RIGHT_DIR / TIMESTAMPS_FILE}: stamp {worst + 1} is "
                    f"{offset[worst] * 1e3:.1f} ms from the left one, over half the frame "
                    f"period; the cameras are not synchronised"
                )
        logger.debug("%s: left/right stamps agree within %.3f ms", root, 1e3 * offset.max())
        return left


def _calib_path(root: Path, name: str) -> Path:
    """`root`/name, or the date folder's copy above it when only that one exists."""
    path = root / name
    if not path.is_file() and (root.resolve().parent / name).is_file():
        return root.resolve().parent / name
    return path
