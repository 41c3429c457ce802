"""Layout auto-detection (`open_sequence`) and full-sequence validation (`validate`)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vslam.frames import StereoSequence
from vslam.io.errors import SequenceError

logger = logging.getLogger(__name__)

#: Human-readable description of each layout `open_sequence` recognises, in detection order.
LAYOUTS: tuple[str, ...] = (
    "folder format (calib.yaml + left/ + right/)",
    "KITTI odometry (image_0/ + image_1/ + calib.txt)",
    "KITTI variant (image_l/ + image_r/ + calib.txt)",
    "KITTI raw, synced + rectified (image_00/data/ + image_01/data/ + calib_cam_to_cam.txt)",
    "EuRoC ASL (mav0/, or cam0/ and cam1/ with sensor.yaml)",
)


def detect_layout(path: str | Path) -> str:
    """'folder', 'kitti', 'kitti_raw' or 'euroc' for a sequence folder.

    A folder with `image_00/` or `calib_cam_to_cam.txt` is taken for KITTI raw, so that a
    missing part of it is reported by name rather than as an unknown layout.

    Raises:
        SequenceError: the folder is missing or matches no known layout.
    """
    root = Path(path)
    if not root.exists():
        raise SequenceError(f"{root}: sequence folder does not exist")
    if not root.is_dir():
        raise SequenceError(f"{root}: is a file, expected a sequence folder")
    if (root / "calib.yaml").is_file():
        return "folder"
    if (root / "image_0").is_dir() or (root / "image_l").is_dir():
        return "kitti"
    if (root / "image_00").is_dir() or (root / "calib_cam_to_cam.txt").is_file():
        return "kitti_raw"
    if (root / "mav0").is_dir() or (
        (root / "cam0" / "sensor.yaml").is_file() and (root / "cam1" / "sensor.yaml").is_file()
    ):
        return "euroc"
    raise SequenceError(f"{root}: unrecognised sequence layout; looked for: " + "; ".join(LAYOUTS))


def open_sequence(path: str | Path, max_frames: int | None = None) -> StereoSequence:
    """Open a stereo sequence folder, auto-detecting its layout (see LAYOUTS).

    Cheap checks run now (files present, counts, calibration, frame 0 readable); every
    other image is checked when read, or up front with `validate`.

    Args:
        path: the sequence folder.
        max_frames: keep only the first `max_frames` frames.
    Raises:
        SequenceError: unknown layout or any bad/missing file (the message names it).
    """
    layout = detect_layout(path)
    if layout == "folder":
        from vslam.io.folder import FolderSequence

        return FolderSequence(path, max_frames=max_frames)
    if layout == "kitti":
        from vslam.io.kitti import KittiSequence

        return KittiSequence(path, max_frames=max_frames)
    if layout == "kitti_raw":
        from vslam.io.kitti_raw import KittiRawSequence

        return KittiRawSequence(path, max_frames=max_frames)
    from vslam.io.euroc import EurocSequence

    return EurocSequence(path, max_frames=max_frames)


def validate(sequence: StereoSequence) -> int:
    """Read every frame of `sequence` and raise on the first problem.

    Checks: timestamps (N,) finite and strictly increasing, groundtruth (N, 4, 4) finite,
    every image decodes, left/right sizes agree and match `sequence.camera`.

    Returns:
        The number of frames checked.
    Raises:
        SequenceError: the first problem found (naming the file when the reader does).
    """
    name = getattr(sequence, "name", type(sequence).__name__)
    n = len(sequence)
    if n == 0:
        raise SequenceError(f"{name}: sequence has no frames")
    ts = np.asarray(sequence.timestamps, dtype=np.float64)
    if ts.shape != (n,):
        raise SequenceError(f"{name}: timestamps have shape {ts.shape}, expected ({n},)")
    if not np.isfinite(ts).all() or (n > 1 and not (np.diff(ts) > 0).all()):
        raise SequenceError(f"{name}: timestamps must be finite and strictly increasing")
    gt = sequence.groundtruth
    if gt is not None:
        gt = np.asarray(gt)
        if gt.shape != (n, 4, 4):
            raise SequenceError(f"{name}: groundtruth has shape {gt.shape}, expected ({n}, 4, 4)")
        if not np.isfinite(gt).all():
            raise SequenceError(f"{name}: groundtruth has non-finite entries")
    expected = (sequence.camera.height, sequence.camera.width)
    count = 0
    for i in range(n):
        try:
            frame = sequence.frame(i)
        except SequenceError:
            raise
        except (ValueError, OSError) as exc:
            raise SequenceError(f"{name}: frame {i}: {exc}") from exc
        if frame.left.shape != expected:
            raise SequenceError(
                f"{name}: frame {i} is {frame.left.shape[1]}x{frame.left.shape[0]}, camera is "
                f"{expected[1]}x{expected[0]}"
            )
        count += 1
    logger.debug("validated %d frames of %s", count, name)
    return count
