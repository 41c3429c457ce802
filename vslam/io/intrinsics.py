"""Known pinhole intrinsics for SfM and the cameras an image set comes from.

Parse `fx,fy,cx,cy`, read a 3x3 K file, check them against the images and the camera model, and
group images by camera (size and EXIF make, model, focal length). Without pycolmap, so the
service's API process validates uploads with the same rules as `vslam.sfm.run_sfm`. Every
problem raises `IntrinsicsError` with a message naming the value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from vslam.geometry.camera import FOCAL_FACTOR_RANGE

#: Longest image side the intrinsics of an image not seen yet are checked against, pixels.
MAX_IMAGE_SIDE_PX = 65536

#: (fx, fy, cx, cy) in pixels of the full-resolution image.
CameraParams = tuple[float, float, float, float]

#: COLMAP models known (fx, fy, cx, cy) can start from: the pinhole part set, distortion zero.
KNOWN_PARAM_MODELS: tuple[str, ...] = (
    "PINHOLE",
    "SIMPLE_PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "FULL_OPENCV",
)
_EXIF_IFD = 0x8769
_MAKE, _MODEL, _FOCAL = 271, 272, 37386


#: Those of them with one focal length (they need fx == fy).
SINGLE_FOCAL_MODELS: tuple[str, ...] = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")


class IntrinsicsError(ValueError):
    """Known intrinsics that are malformed or absurd for the images."""


def check_camera_params(
    params: Sequence[float], width: int | None = None, height: int | None = None
) -> CameraParams:
    """Validate (fx, fy, cx, cy), in pixels; with the image size, the principal point must lie
    inside the image ([0, width] x [0, height]).

    Raises:
        IntrinsicsError: not 4 numbers, a non-finite value, fx or fy <= 0 or out of
            FOCAL_FACTOR_RANGE times the image's longer side (at most `MAX_IMAGE_SIDE_PX`
            without the size), or the principal point outside the image.
    """
    values = list(params)
    if len(values) != 4:
        raise IntrinsicsError(f"camera params must be 4 numbers fx,fy,cx,cy, got {len(values)}")
    try:
        fx, fy, cx, cy = (float(v) for v in values)
    except (TypeError, ValueError):
        raise IntrinsicsError(f"camera params must be numbers, got {values!r}") from None
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise IntrinsicsError(f"camera params must be finite, got {[fx, fy, cx, cy]}")
    if fx <= 0 or fy <= 0:
        raise IntrinsicsError(f"focal lengths must be > 0 px, got fx={fx:g}, fy={fy:g}")
    # The stereo calibrations' range (`check_stereo_calibration`): the focal length within
    # FOCAL_FACTOR_RANGE times the image's longer side (any image up to MAX_IMAGE_SIDE_PX when
    # its size is not known yet), the principal point within such an image.
    side = max(width, height) if width is not None and height is not None else MAX_IMAGE_SIDE_PX
    lo, hi = (
        FOCAL_FACTOR_RANGE[0] * (side if width is not None else 1),
        FOCAL_FACTOR_RANGE[1] * side,
    )
    for name, value in (("fx", fx), ("fy", fy)):
        if not lo <= value <= hi:
            raise IntrinsicsError(
                f"{name} = {value:g} px is out of range [{lo:g}, {hi:g}] px"
                + (f" for a {width}x{height} image" if width is not None else "")
            )
    if max(abs(cx), abs(cy)) > MAX_IMAGE_SIDE_PX:
        raise IntrinsicsError(
            f"principal point ({cx:g}, {cy:g}) lies outside any image of at most "
            f"{MAX_IMAGE_SIDE_PX} px a side"
        )
    if width is not None and height is not None and not (0 <= cx <= width and 0 <= cy <= height):
        raise IntrinsicsError(
            f"principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image"
        )
    return fx, fy, cx, cy


def parse_camera_params(text: str) -> CameraParams:
    """`"fx,fy,cx,cy"` (pixels) as floats, checked by `check_camera_params` (no image size)."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise IntrinsicsError(
            f"camera params must be 4 numbers fx,fy,cx,cy, got {text!r}"
        ) from None
    return check_camera_params(values)


def read_k_file(path: str | Path) -> CameraParams:
    """(fx, fy, cx, cy) from a text file holding a 3x3 K matrix: 3 rows of 3 numbers (blank
    lines and `#` comments ignored), K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].

    Raises:
        IntrinsicsError: the file is missing or unreadable, not 3x3 numbers, has skew or a last
            row other than (0, 0, 1), or absurd values (see `check_camera_params`).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise IntrinsicsError(f"{p}: cannot read the K file ({exc})") from None
    rows = [line.split("#", 1)[0].split() for line in text.splitlines()]
    rows = [r for r in rows if r]
    try:
        K = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    except ValueError:
        raise IntrinsicsError(f"{p}: a K file holds 3 rows of 3 numbers") from None
    if K.shape != (3, 3):
        raise IntrinsicsError(
            f"{p}: a K file holds 3 rows of 3 numbers, found {len(rows)} rows "
            f"of {sorted({len(r) for r in rows})} numbers"
        )
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        raise IntrinsicsError(f"{p}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K}")
    if K[0, 1] != 0.0:
        raise IntrinsicsError(f"{p}: K has skew {K[0, 1]:g}; the pinhole models have none")
    try:
        return check_camera_params((K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    except IntrinsicsError as exc:
        raise IntrinsicsError(f"{p}: {exc}") from None


def check_known_model(camera_model: str, params: CameraParams) -> None:
    """Raise IntrinsicsError when known (fx, fy, cx, cy) cannot start `camera_model`."""
    if camera_model not in KNOWN_PARAM_MODELS:
        raise IntrinsicsError(
            f"known camera params need one of the models {', '.join(KNOWN_PARAM_MODELS)}, "
            f"got {camera_model!r}"
        )
    fx, fy = params[0], params[1]
    if camera_model in SINGLE_FOCAL_MODELS and fx != fy:
        raise IntrinsicsError(
            f"{camera_model} has one focal length but fx={fx:g} != fy={fy:g}; use PINHOLE"
        )


def image_key(path: Path) -> tuple[Any, ...] | None:
    """(width, height, EXIF make, model, focal length mm) of an image, read without decoding
    it; None when the file is not an image Pillow reads."""
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            focal = exif.get_ifd(_EXIF_IFD).get(_FOCAL)
            return (
                im.size[0],
                im.size[1],
                exif.get(_MAKE),
                exif.get(_MODEL),
                None if focal is None else float(focal),
            )
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError):
        return None


def group_images(root: Path, names: Sequence[str]) -> tuple[list[list[str]], list[tuple]]:
    """Images grouped by `image_key`, groups in order of first appearance; unreadable images
    join the first group (pycolmap then reports them unread). Returns (groups, their keys)."""
    groups: dict[tuple, list[str]] = {}
    unreadable: list[str] = []
    for name in names:
        key = image_key(root / name)
        if key is None:
            unreadable.append(name)
        else:
            groups.setdefault(key, []).append(name)
    keys = list(groups)
    lists = [groups[k] for k in keys]
    if not lists:
        return [list(unreadable)], [()]
    lists[0] = sorted(lists[0] + unreadable, key=list(names).index)
    return lists, keys


def describe_camera(key: tuple) -> str:
    """An `image_key` as text, e.g. "1296x1936 NIKON CORPORATION NIKON D60 29 mm"."""
    w, h, make, model, focal = key
    exif = " ".join(str(v) for v in (make, model) if v)
    return f"{w}x{h}" + (f" {exif}" if exif else "") + (f" {focal:g} mm" if focal else "")
