"""Our own stereo folder format (used by `sample_sequences/` and the synthetic renderer).

Layout:
    calib.yaml        fx, fy, cx, cy (pixels), baseline (metres), width, height (pixels),
                      optional rate_hz (default 10).
    left/, right/     rectified images with the same file names (png or jpg), sorted by name.
    times.txt         optional, one timestamp (s) per line; else frames are 1/rate_hz apart.
    groundtruth.txt   optional TUM trajectory (`t tx ty tz qx qy qz qw`, world_from_cam0).
                      Matched by line order when it has one pose per frame, else by nearest
                      timestamp within 1 ms (every frame must find one).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from vslam.frames import StereoFrame
from vslam.geometry.camera import StereoCamera
from vslam.io.base import (
    IMAGE_EXTENSIONS,
    ImageStereoSequence,
    list_images,
    make_stereo_camera,
    number_entry,
    parse_float,
)
from vslam.io.errors import SequenceError
from vslam.io.safe_yaml import read_yaml_file
from vslam.io.trajectory import nearest_timestamps, read_tum, write_tum
from vslam.types import FloatArray

logger = logging.getLogger(__name__)


DEFAULT_RATE_HZ = 10.0
GT_MATCH_TOLERANCE_S = 1e-3
_REQUIRED_KEYS = ("fx", "fy", "cx", "cy", "baseline", "width", "height")


def _read_calib_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise SequenceError(f"{path}: calibration file is missing")
    data = read_yaml_file(path)
    if not isinstance(data, dict):
        raise SequenceError(f"{path}: calibration must be a YAML mapping of {_REQUIRED_KEYS}")
    missing = [k for k in _REQUIRED_KEYS if k not in data]
    if missing:
        raise SequenceError(f"{path}: calibration is missing key(s) {', '.join(missing)}")
    return data


def _integer(data: dict[str, Any], key: str, path: Path) -> int:
    value = number_entry(data, key, path)
    if value != int(value):
        raise SequenceError(f"{path}: {key} must be an integer number of pixels, got {value}")
    return int(value)


def camera_from_calib_yaml(path: Path) -> tuple[StereoCamera, float]:
    """(StereoCamera, rate_hz) from a folder-format `calib.yaml`."""
    data = _read_calib_yaml(path)
    vals = {k: number_entry(data, k, path) for k in ("fx", "fy", "cx", "cy", "baseline")}
    width, height = _integer(data, "width", path), _integer(data, "height", path)
    rate = (
        number_entry(data, "rate_hz", path) if data.get("rate_hz") is not None else DEFAULT_RATE_HZ
    )
    if rate <= 0:
        raise SequenceError(f"{path}: rate_hz must be positive, got {rate}")
    camera = make_stereo_camera(
        vals["fx"], vals["fy"], vals["cx"], vals["cy"], vals["baseline"], width, height, path
    )
    return camera, rate


def _read_times(path: Path) -> FloatArray:
    values = []
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        values.append(parse_float(line.split()[0], f"{path} line {lineno}"))
    return np.asarray(values, dtype=np.float64)


def _match_groundtruth(path: Path, timestamps: FloatArray) -> FloatArray:
    poses, gt_t = read_tum(path)
    n = timestamps.shape[0]
    if poses.shape[0] == n:
        return poses
    if poses.shape[0] == 0:
        raise SequenceError(f"{path}: ground-truth count mismatch: no poses for {n} frames")
    rows, err = nearest_timestamps(gt_t, timestamps)
    unmatched = np.flatnonzero(err > GT_MATCH_TOLERANCE_S)
    if unmatched.size:
        i = int(unmatched[0])
        raise SequenceError(
            f"{path}: ground-truth count mismatch: {poses.shape[0]} poses for {n} frames, and "
            f"{unmatched.size} frame(s) have no pose within {GT_MATCH_TOLERANCE_S * 1e3:g} ms "
            f"(first: frame {i} at t={timestamps[i]:.6f} s)"
        )
    return poses[rows]


class FolderSequence(ImageStereoSequence):
    """A sequence in our folder format (see module docstring).

    Args:
        path: the sequence folder.
        max_frames: keep only the first `max_frames` frames.
    """

    layout = "folder"

    def __init__(self, path: str | Path, max_frames: int | None = None) -> None:
        root = Path(path)
        if not root.is_dir():
            raise SequenceError(f"{root}: sequence folder is missing")
        calib = root / "calib.yaml"
        camera, rate = camera_from_calib_yaml(calib)
        left = list_images(root / "left", "left")
        right = list_images(root / "right", "right")
        if len(left) != len(right):
            raise SequenceError(
                f"{root}: left/right image count mismatch: {len(left)} in left/ vs "
                f"{len(right)} in right/"
            )
        left_names = [p.name for p in left]
        right_names = [p.name for p in right]
        if left_names != right_names:
            only_left = sorted(set(left_names) - set(right_names))
            only_right = sorted(set(right_names) - set(left_names))
            detail = (
                f"{only_left[0]} only in left/" if only_left else f"{only_right[0]} only in right/"
            )
            raise SequenceError(
                f"{root}: left/ and right/ must hold the same file names ({detail})"
            )

        times_path = root / "times.txt"
        if times_path.is_file():
            timestamps = _read_times(times_path)
            if timestamps.shape[0] != len(left):
                raise SequenceError(
                    f"{times_path}: {timestamps.shape[0]} timestamps for {len(left)} frames"
                )
        else:
            timestamps = np.arange(len(left), dtype=np.float64) / rate

        gt_path = root / "groundtruth.txt"
        groundtruth = _match_groundtruth(gt_path, timestamps) if gt_path.is_file() else None
        super().__init__(
            name=root.resolve().name,
            root=root,
            camera=camera,
            left_paths=left,
            right_paths=right,
            timestamps=timestamps,
            groundtruth=groundtruth,
            raw_size=(camera.width, camera.height),
            max_frames=max_frames,
            size_source=f"{calib.name} width/height",
        )


def _as_gray(img: np.ndarray, what: str) -> NDArray[np.uint8]:
    arr = np.asarray(img)
    if arr.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8, got {arr.dtype}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    elif arr.ndim == 3 and arr.shape[2] == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
    if arr.ndim != 2:
        raise ValueError(f"{what} must be a (H, W) grayscale image, got shape {arr.shape}")
    return arr


def write_folder_sequence(
    out_dir: str | Path,
    camera: StereoCamera,
    frames: Iterable[tuple[np.ndarray, np.ndarray] | StereoFrame],
    timestamps: np.ndarray,
    groundtruth: np.ndarray | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a sequence in the folder format (lossless PNG, `%06d.png` names).

    Args:
        out_dir: output folder (created; existing files with the same names are overwritten).
        camera: rectified stereo camera; its width/height must be set and match the images.
        frames: iterable of (left, right) (H, W) uint8 images (BGR (H, W, 3) is converted to
            gray) or StereoFrame objects; consumed once, one frame at a time.
        timestamps: (N,) float64 seconds, strictly increasing, one per frame.
        groundtruth: optional (N, 4, 4) float64 world_from_cam0, written as TUM.
        overwrite: delete images already in `out_dir/left` and `out_dir/right` first; when
            False (default) such images raise FileExistsError (stale frames would be read back).
    Returns:
        The output folder path.
    Raises:
        ValueError: inconsistent arguments (frame count, image size, dtype).
        FileExistsError: images already present and `overwrite` is False.
        SequenceError: an image could not be written.
    """
    out = Path(out_dir)
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if not np.isfinite(ts).all() or (ts.shape[0] > 1 and not (np.diff(ts) > 0).all()):
        raise ValueError("timestamps must be finite and strictly increasing")
    if camera.width <= 0 or camera.height <= 0:
        raise ValueError("camera width/height must be set to write a folder sequence")
    gt = None
    if groundtruth is not None:
        gt = np.asarray(groundtruth, dtype=np.float64)
        if gt.shape != (ts.shape[0], 4, 4):
            raise ValueError(f"groundtruth must have shape ({ts.shape[0]}, 4, 4), got {gt.shape}")
    left_dir, right_dir = out / "left", out / "right"
    for folder in (left_dir, right_dir):
        existing = (
            [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
            if folder.is_dir()
            else []
        )
        if existing and not overwrite:
            raise FileExistsError(f"{folder} already holds {len(existing)} image(s)")
        for p in existing:
            p.unlink()
        folder.mkdir(parents=True, exist_ok=True)
    stale_gt = out / "groundtruth.txt"
    if gt is None and stale_gt.is_file():
        if not overwrite:
            raise FileExistsError(f"{stale_gt} exists but no groundtruth was given")
        stale_gt.unlink()

    count = 0
    for i, item in enumerate(frames):
        if i >= ts.shape[0]:
            raise ValueError(f"more frames than the {ts.shape[0]} timestamps given")
        left_img, right_img = (item.left, item.right) if isinstance(item, StereoFrame) else item
        for side, img, folder in (("left", left_img, left_dir), ("right", right_img, right_dir)):
            gray = _as_gray(img, f"frame {i} {side} image")
            if gray.shape != (camera.height, camera.width):
                raise ValueError(
                    f"frame {i} {side} image is {gray.shape[1]}x{gray.shape[0]}, camera is "
                    f"{camera.width}x{camera.height}"
                )
            target = folder / f"{i:06d}.png"
            if not cv2.imwrite(str(target), gray):
                raise SequenceError(f"{target}: cv2.imwrite failed")
        count += 1
    if count != ts.shape[0]:
        raise ValueError(f"got {count} frames for {ts.shape[0]} timestamps")

    calib: dict[str, float | int] = {
        "fx": float(camera.left.fx),
        "fy": float(camera.left.fy),
        "cx": float(camera.left.cx),
        "cy": float(camera.left.cy),
        "baseline": float(camera.baseline),
        "width": int(camera.width),
        "height": int(camera.height),
    }
    if ts.shape[0] > 1:
        calib["rate_hz"] = float(1.0 / np.median(np.diff(ts)))
    (out / "calib.yaml").write_text(yaml.safe_dump(calib, sort_keys=False), encoding="utf-8")
    (out / "times.txt").write_text("".join(f"{t:.9f}\n" for t in ts), encoding="utf-8")
    if gt is not None:
        write_tum(out / "groundtruth.txt", gt, ts)
    logger.info("wrote %d stereo frames to %s", count, out)
    return out
