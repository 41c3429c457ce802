"""Which camera each SfM image gets, with estimated or known intrinsics.

`camera_mode` chooses how images map to cameras:

- "auto" (default): images with the same size and the same EXIF make, model and focal length
  (where present) come from one camera; a set from one camera gets a single shared camera (as
  COLMAP's `single_camera`), a mixed set one camera per such group. pycolmap's own AUTO mode
  gives every image its own camera unless the options say otherwise, so it is not used.
- "single": one camera for all; images of another size than the first are skipped.
- "per_image": every image its own intrinsics.

Known intrinsics (fx, fy, cx, cy in pixels) describe the one shared camera, in the PINHOLE model
by default: it is exactly what a K matrix says (two focal lengths, no distortion). Another model
may be chosen (its distortion starts at zero, so "refine" can estimate it); single-focal models
need fx == fy.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import pycolmap

from vslam.io.intrinsics import (
    CameraParams,
    IntrinsicsError,
    check_camera_params,
    check_known_model,
    describe_camera,
    group_images,
)

log = logging.getLogger(__name__)

#: Camera models pycolmap can estimate (COLMAP names).
CAMERA_MODELS: tuple[str, ...] = tuple(
    name for name in pycolmap.CameraModelId.__members__ if name != "INVALID"
)
CameraMode = Literal["auto", "single", "per_image"]
CAMERA_MODES: tuple[str, ...] = ("auto", "single", "per_image")
Intrinsics = Literal["fixed", "refine"]
INTRINSICS: tuple[str, ...] = ("fixed", "refine")


class CameraSetupError(ValueError):
    """Camera options that do not fit together or do not fit the images."""


def known_params_string(camera_model: str, params: CameraParams) -> str:
    """The model's full parameter list (COLMAP order) from (fx, fy, cx, cy), distortion zero, as
    pycolmap's `ImageReaderOptions.camera_params` string."""
    try:
        check_known_model(camera_model, params)
    except IntrinsicsError as exc:
        raise CameraSetupError(str(exc)) from None
    fx, fy, cx, cy = params
    cam = pycolmap.Camera.create_from_model_name(1, camera_model, fx, 100, 100)
    focal = list(cam.focal_length_idxs())
    values = [0.0] * len(cam.params)
    values[focal[0]] = fx
    if len(focal) == 2:
        values[focal[1]] = fy
    px, py = cam.principal_point_idxs()
    values[px], values[py] = cx, cy
    return ",".join(repr(float(v)) for v in values)


@dataclass(frozen=True)
class CameraPlan:
    """How the images of a run get cameras (see `plan_cameras`).

    Attributes:
        names: every image, in run order.
        requested: the camera_mode asked for ("auto", "single", "per_image").
        mode: the mode used: "single" (one shared camera), "per_group" or "per_image".
        model: the COLMAP camera model.
        groups: image names per camera group (one group for "single" and "per_image").
        descriptions: each group's size and EXIF camera, e.g. "1536x1024 NIKON D60 29 mm".
        params: known (fx, fy, cx, cy) in pixels, or None (estimated).
        params_string: the model's full known parameter list for pycolmap, or "".
    """

    names: list[str]
    requested: str
    mode: str
    model: str
    groups: list[list[str]]
    descriptions: list[str]
    params: CameraParams | None = None
    params_string: str = ""

    def summary(self) -> dict[str, Any]:
        """The summary's camera facts known before mapping."""
        return {
            "mode_requested": self.requested,
            "mode": self.mode,
            "num_cameras": None,
            "model": self.model,
            "source": "estimated" if self.params is None else "known",
            "given_params": None if self.params is None else [float(v) for v in self.params],
            "groups": [
                {"images": len(g), "camera": d}
                for g, d in zip(self.groups, self.descriptions, strict=True)
            ],
        }


def plan_cameras(
    root: Path,
    names: Sequence[str],
    *,
    camera_model: str,
    camera_mode: str,
    camera_params: CameraParams | None,
) -> CameraPlan:
    """Decide the cameras from the image sizes and EXIF (nothing is written).

    Raises:
        CameraSetupError: known params with "per_image" or with images from several cameras
            in "auto", a principal point outside the image, or a model that cannot take them.
    """
    groups, keys = group_images(root, names)
    descriptions = [describe_camera(k) if k else "unreadable" for k in keys]
    if camera_mode == "per_image":
        mode = "per_image"
    elif camera_mode == "single" or len(groups) == 1:
        mode = "single"
    else:
        mode = "per_group"
    if camera_params is None:
        return CameraPlan(list(names), camera_mode, mode, camera_model, groups, descriptions)
    if mode == "per_image":
        raise CameraSetupError(
            "camera params describe one camera shared by all images; camera_mode "
            "'per_image' gives every image its own: use 'auto' or 'single'"
        )
    if mode == "per_group":
        found = "; ".join(f"{len(g)} x {d}" for g, d in zip(groups, descriptions, strict=True))
        raise CameraSetupError(
            f"camera params describe one camera, but the images come from {len(groups)} "
            f"cameras ({found}); use camera_mode 'single' to keep the first camera's images"
        )
    width, height = keys[0][:2] if keys[0] else (None, None)
    try:
        check_camera_params(camera_params, width, height)
    except IntrinsicsError as exc:
        raise CameraSetupError(str(exc)) from None
    return CameraPlan(
        list(names),
        camera_mode,
        mode,
        camera_model,
        groups,
        descriptions,
        camera_params,
        known_params_string(camera_model, camera_params),
    )


def import_cameras(
    db: Path, root: Path, plan: CameraPlan
) -> tuple[pycolmap.ImageReaderOptions, pycolmap.CameraMode, int]:
    """Import the images of `plan` into the database `db` (created) with their cameras.

    Returns:
        the reader options and pycolmap camera mode for feature extraction (which keeps the
        cameras imported here: images already in the database keep theirs), and the number of
        cameras in the database.
    """
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = plan.model
    reader.camera_params = plan.params_string
    pycolmap.Database.open(str(db)).close()
    if plan.mode == "per_image":
        imports = [(pycolmap.CameraMode.PER_IMAGE, plan.names)]
    elif plan.mode == "per_group":
        imports = [(pycolmap.CameraMode.SINGLE, g) for g in plan.groups]
    else:
        imports = [(pycolmap.CameraMode.SINGLE, plan.names)]
    for mode, group in imports:
        pycolmap.import_images(
            str(db), str(root), camera_mode=mode, image_names=group, options=reader
        )
    with pycolmap.Database.open(str(db)) as database:
        num_cameras = int(database.num_cameras())
    log.info("cameras: %s, %d camera(s), %s", plan.mode, num_cameras, plan.summary()["source"])
    return reader, imports[0][0], num_cameras


def unread_reason(path: Path, camera_mode: str) -> str:
    """Why pycolmap did not import an image file."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return "not read (unreadable or unsupported image file)"
    if camera_mode == "single":
        return (
            f"not used: its size {img.shape[1]}x{img.shape[0]} differs from the single "
            "camera's (camera_mode 'single'; use 'auto' for mixed sizes)"
        )
    return "not imported by pycolmap"
