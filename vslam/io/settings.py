"""Camera files users bring: `read_camera_file` reads a rectified stereo camera from
    - a KITTI `calib.txt` (P0/P1 projection matrices),
    - a vslam `calib.yaml` (fx, fy, cx, cy, baseline[, width, height]),
    - an ORB-SLAM3 settings file, old (`Camera.fx`, ..., `Camera.bf`) or 1.0 format
      (`Camera1.fx`, ..., `Stereo.b`), `%YAML:1.0` and `!!opencv-matrix` tolerated,
    - a stella_vslam (OpenVSLAM) config (`Camera:` with fx, fy, cx, cy, `focal_x_baseline`,
      `cols`, `rows`).
Only the camera is imported (ORB extractor and tracking parameters are not vslam's and are
ignored). The images must be rectified: a settings file with distortion, a second camera of its
own intrinsics or a stereo extrinsic (`Stereo.T_c1_c2`, unrectified EuRoC-style) is refused
with a message saying so.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from vslam.geometry.camera import StereoCamera
from vslam.io.base import make_stereo_camera, number_entry
from vslam.io.errors import SequenceError
from vslam.io.safe_yaml import read_opencv_yaml

__all__ = ["camera_from_mapping", "read_camera_file", "read_settings_yaml"]

log = logging.getLogger(__name__)

_DISTORTION = ("k1", "k2", "k3", "p1", "p2")


def read_settings_yaml(path: Path) -> dict[str, Any]:
    """A YAML mapping from `path`, OpenCV's `%YAML:1.0` header and `!!opencv-matrix` tags
    dropped (ORB-SLAM3 writes both)."""
    return read_opencv_yaml(path)


def _size(data: dict[str, Any], keys: tuple[str, str], size: tuple[int, int] | None, path: Path):  # noqa: ANN202
    """(width, height): the file's, checked against the images' `size` when both are known."""
    wk, hk = keys
    if wk in data and hk in data:
        w, h = number_entry(data, wk, path), number_entry(data, hk, path)
        if w != int(w) or h != int(h):
            raise SequenceError(f"{path}: {wk} and {hk} must be integers, got {w} x {h}")
        if size is not None and (int(w), int(h)) != tuple(size):
            raise SequenceError(
                f"{path}: the camera is {int(w)}x{int(h)} ({wk}, {hk}) but the images are "
                f"{size[0]}x{size[1]}"
            )
        return int(w), int(h)
    if size is None:
        raise SequenceError(f"{path}: no image size ({wk}, {hk}) and none known from images")
    return size


def _refuse_unrectified(data: dict[str, Any], prefix: str, path: Path) -> None:
    for k in _DISTORTION:
        key = f"{prefix}{k}"
        if key in data and abs(number_entry(data, key, path)) > 0:
            raise SequenceError(
                f"{path}: {key} = {data[key]}: the camera has distortion; vslam needs rectified "
                "images and their rectified camera (distortion 0)"
            )


def _orbslam3(data: dict[str, Any], path: Path, size: tuple[int, int] | None) -> StereoCamera:
    if "Stereo.T_c1_c2" in data or "Camera2.fx" in data:
        raise SequenceError(
            f"{path}: ORB-SLAM3 settings of an unrectified pair (Camera2 / Stereo.T_c1_c2); "
            "vslam needs rectified images: give the rectified camera (Camera1 and Stereo.b)"
        )
    cam = "Camera1." if "Camera1.fx" in data else "Camera."
    missing = [f"{cam}{k}" for k in ("fx", "fy", "cx", "cy") if f"{cam}{k}" not in data]
    if missing:
        raise SequenceError(f"{path}: ORB-SLAM3 settings without {', '.join(missing)}")
    _refuse_unrectified(data, cam, path)
    fx, fy, cx, cy = (number_entry(data, f"{cam}{k}", path) for k in ("fx", "fy", "cx", "cy"))
    if "Stereo.b" in data:
        baseline = number_entry(data, "Stereo.b", path)
    elif "Camera.bf" in data:
        baseline = number_entry(data, "Camera.bf", path) / fx
    else:
        raise SequenceError(
            f"{path}: ORB-SLAM3 settings without a baseline (Stereo.b or Camera.bf)"
        )
    w, h = _size(data, ("Camera.width", "Camera.height"), size, path)
    return make_stereo_camera(fx, fy, cx, cy, baseline, w, h, path)


def _stella(data: dict[str, Any], path: Path, size: tuple[int, int] | None) -> StereoCamera:
    cam = data["Camera"]
    if not isinstance(cam, dict):
        raise SequenceError(f"{path}: Camera must be a mapping")
    where = f"{path} Camera"
    setup = str(cam.get("setup", "stereo"))
    if setup != "stereo":
        raise SequenceError(f"{where}: setup is {setup!r}; vslam needs a stereo camera")
    model = str(cam.get("model", "perspective"))
    if model != "perspective":
        raise SequenceError(f"{where}: model {model!r}; only perspective (pinhole) is read")
    missing = [k for k in ("fx", "fy", "cx", "cy", "focal_x_baseline") if k not in cam]
    if missing:
        raise SequenceError(f"{where}: missing {', '.join(missing)}")
    _refuse_unrectified(cam, "", Path(where))
    fx, fy, cx, cy, fb = (
        number_entry(cam, k, path) for k in ("fx", "fy", "cx", "cy", "focal_x_baseline")
    )
    w, h = _size(cam, ("cols", "rows"), size, path)
    return make_stereo_camera(fx, fy, cx, cy, fb / fx, w, h, path)


def camera_from_mapping(
    data: dict[str, Any], path: Path, size: tuple[int, int] | None = None
) -> StereoCamera:
    """The rectified camera of a settings mapping (ORB-SLAM3, stella_vslam or vslam's own
    fx/fy/cx/cy/baseline keys); `size` (width, height) is the images', checked against the
    file's. Raises SequenceError naming `path` and the key."""
    if isinstance(data.get("Camera"), dict):
        return _stella(data, path, size)
    if any(k.startswith(("Camera.", "Camera1.")) for k in data):
        return _orbslam3(data, path, size)
    missing = [k for k in ("fx", "fy", "cx", "cy", "baseline") if k not in data]
    if missing:
        raise SequenceError(
            f"{path}: not a camera file: no ORB-SLAM3 (Camera.fx, ...), stella_vslam (Camera:) "
            f"or vslam keys (missing {', '.join(missing)})"
        )
    fx, fy, cx, cy, b = (number_entry(data, k, path) for k in ("fx", "fy", "cx", "cy", "baseline"))
    w, h = _size(data, ("width", "height"), size, path)
    return make_stereo_camera(fx, fy, cx, cy, b, w, h, path)


def read_camera_file(path: str | Path, size: tuple[int, int] | None = None) -> StereoCamera:
    """The rectified stereo camera of `path` (see the module docstring for the formats).

    Args:
        size: (width, height) of the images, px; needed by a KITTI calib.txt (which has none)
            and checked against a file that has one.
    Raises:
        SequenceError: unreadable or unknown file, a missing or bad value, an unrectified
            camera; the message names the file and the key.
    """
    p = Path(path)
    if p.suffix.lower() in (".yaml", ".yml"):
        return camera_from_mapping(read_settings_yaml(p), p, size)
    if not p.is_file():
        raise SequenceError(f"{p}: no such camera file")
    from vslam.io.kitti import parse_kitti_calib, stereo_camera_from_projections

    if size is None:
        raise SequenceError(f"{p}: a KITTI calib.txt has no image size; none known from images")
    P0, P1 = parse_kitti_calib(p)
    return stereo_camera_from_projections(P0, P1, size[0], size[1], p)
