"""Where the camera sits on the body: T_BS (body_from_sensor) for evaluating against ground truth
of a body (an IMU, a vehicle) rather than of the camera (`vslam eval --gt-frame body --t-bs`).

vslam's poses are of the *rectified* left camera. EuRoC's ground truth is of the IMU body, with
cam0 at `T_BS` (`mav0/cam0/sensor.yaml`), and vslam rectifies cam0 by the rotation
`rect_from_cam0` of OpenCV's stereoRectify. So the ground truth of vslam's camera is

    world_from_rect = world_from_body @ body_from_cam0 @ cam0_from_rect

`read_body_from_camera` gives `body_from_cam0 @ cam0_from_rect` from
    - a EuRoC `sensor.yaml` of cam0: its T_BS, and, when `../cam1/sensor.yaml` is beside it,
      the rectification vslam applies to that pair (else cam0 as it is);
    - a EuRoC dataset folder (holding `mav0/`, or `mav0/` itself): cam0 and cam1 from it;
    - a text file of 16 (a 4x4 matrix) or 12 numbers (3x4, last row 0 0 0 1), row-major:
      body_from_camera of the camera vslam's poses are of.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.geometry.se3 import check_se3, invert_se3
from vslam.io.base import parse_float
from vslam.io.errors import SequenceError
from vslam.types import FloatArray

__all__ = ["camera_groundtruth", "read_body_from_camera"]


def _rectified(cam0_yaml: Path) -> FloatArray:
    """body_from_rect0 of the EuRoC pair whose cam0 is `cam0_yaml` (rectified when cam1's
    sensor.yaml is beside it)."""
    from vslam.io.euroc import _rectify, parse_camera_calib

    c0 = parse_camera_calib(cam0_yaml)
    cam1 = cam0_yaml.parent.parent / "cam1" / "sensor.yaml"
    if not cam1.is_file():
        return c0.body_from_sensor
    c1 = parse_camera_calib(cam1)
    _, rect_from_cam0, _ = _rectify(c0, c1, (c0.width, c0.height), cam0_yaml.parent.parent)
    return c0.body_from_sensor @ invert_se3(rect_from_cam0)


def _matrix_file(path: Path) -> FloatArray:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SequenceError(f"{path}: cannot read T_BS ({exc})") from None
    fields = [
        f
        for line in text.splitlines()
        if line.strip() and not line.lstrip().startswith("#")
        for f in line.replace(",", " ").replace("[", " ").replace("]", " ").split()
    ]
    if len(fields) not in (12, 16):
        raise SequenceError(
            f"{path}: T_BS needs 16 numbers (4x4) or 12 (3x4), row-major; got {len(fields)}"
        )
    values = np.array([parse_float(f, f"{path}: T_BS") for f in fields])
    T = np.eye(4)
    T[: len(values) // 4] = values.reshape(-1, 4)
    try:
        return check_se3(T, f"{path}: T_BS", atol=1e-4)
    except ValueError as exc:
        raise SequenceError(str(exc)) from None


def read_body_from_camera(path: str | Path) -> FloatArray:
    """(4, 4) body_from_camera of the camera vslam's poses are of, from `path` (see the module
    docstring for what it may be). Raises SequenceError naming the file."""
    p = Path(path)
    if p.is_dir():
        from vslam.io.euroc import find_mav0

        return _rectified(find_mav0(p) / "cam0" / "sensor.yaml")
    if not p.is_file():
        raise SequenceError(f"{p}: no such T_BS file")
    if p.suffix.lower() in (".yaml", ".yml"):
        return _rectified(p)
    return _matrix_file(p)


def camera_groundtruth(world_from_body: FloatArray, body_from_camera: FloatArray) -> FloatArray:
    """(N, 4, 4) world_from_camera of body poses (N, 4, 4) with the camera at
    `body_from_camera` (4, 4)."""
    return np.asarray(world_from_body, dtype=np.float64) @ np.asarray(body_from_camera)
