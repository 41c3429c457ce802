"""KITTI raw recordings in the "synced + rectified" export (one `<date>_drive_<nnnn>_sync` folder).

Layout:
    image_00/data/*.png      left (grey camera 0) rectified images, one per frame
    image_01/data/*.png      right (grey camera 1), the same file names
    image_0?/timestamps.txt  one `YYYY-MM-DD hh:mm:ss.nnnnnnnnn` per frame (local time, ~10 Hz)
    calib_cam_to_cam.txt     in the drive folder or, as the KITTI download has it, in the date
                             folder above it; `key: numbers` lines. The rectified projections
                             `P_rect_00` and `P_rect_01` (row-major 3x4) and the rectified size
                             `S_rect_00` (width height) are read, the raw K_/D_/R_/T_ ignored.
    oxts/                    GPS/IMU poses, not read yet (the sequence has no ground truth).

Timestamps become seconds since the first left frame, computed in integer nanoseconds.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from vslam.io.base import ImageStereoSequence, list_images
from vslam.io.errors import SequenceError
from vslam.io.kitti import calib_numbers, read_calib_lines, stereo_camera_from_projections
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

LEFT_DIR, RIGHT_DIR = "image_00", "image_01"
CALIB_FILE = "calib_cam_to_cam.txt"
TIMESTAMPS_FILE = "timestamps.txt"
#: Calibration keys read: the rectified projections of cameras 00 and 01, the rectified size.
P_LEFT, P_RIGHT, SIZE_KEY = "P_rect_00", "P_rect_01", "S_rect_00"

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


class KittiRawSequence(ImageStereoSequence):
    """A KITTI raw synced + rectified drive folder (see module docstring); no ground truth.

    Args:
        path: the drive folder (holding `image_00/`, `image_01/` and `calib_cam_to_cam.txt`,
            which may instead be in the folder above).
        max_frames: keep only the first `max_frames` frames.
    Raises:
        SequenceError: a missing folder or file, a count or name mismatch between the cameras
            or their timestamps, an unparsable or non-increasing timestamp, a missing or
            malformed calibration entry, an out-of-range calibration (the message names the file).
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
        timestamps = self._timestamps(root, len(left))

        calib = root / CALIB_FILE
        if not calib.is_file() and (root.resolve().parent / CALIB_FILE).is_file():
            calib = root.resolve().parent / CALIB_FILE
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
        if (root / "oxts").is_dir():
            logger.info(
                "%s: oxts/ (GPS/IMU) is not read yet; the sequence has no ground truth", root
            )
        super().__init__(
            name=root.resolve().name,
            root=root,
            camera=camera,
            left_paths=left,
            right_paths=right,
            timestamps=timestamps,
            groundtruth=None,
            raw_size=(width, height),
            max_frames=max_frames,
            size_source=f"{SIZE_KEY} in {calib.name}",
        )

    @staticmethod
    def _timestamps(root: Path, frames: int) -> FloatArray:
        """(frames,) seconds since the first left frame, after checking both cameras' files."""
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
        return seconds_since(left, left[0])
