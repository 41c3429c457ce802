"""The one place converting between vslam's arrays and pycolmap's reconstruction types.

vslam names transforms by frames (`world_from_cam`, 4x4 matrices) and puts the pixel origin at
the centre of the top-left pixel; COLMAP stores `cam_from_world` (`pycolmap.Rigid3d`) and puts
the origin at the top-left corner of that pixel, so COLMAP pixel = vslam pixel + 0.5 (the
principal point and every 2D observation shift by half a pixel; reprojection errors do not
change). Everything else in vslam (export, SfM) sees only `ColmapModel`, a plain-NumPy mirror of
a COLMAP model, and calls the functions below.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pycolmap
from numpy.typing import NDArray

from vslam.geometry.se3 import invert_se3
from vslam.types import FloatArray

log = logging.getLogger(__name__)

ModelFormat = Literal["binary", "text"]

#: COLMAP pixel coordinates minus vslam pixel coordinates.
PIXEL_OFFSET = 0.5

#: Files of a COLMAP model folder written by pycolmap 4 (binary / text).
MODEL_FILES = {
    "binary": ("cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"),
    "text": ("cameras.txt", "images.txt", "points3D.txt", "frames.txt", "rigs.txt"),
}


@dataclass
class ColmapCamera:
    """One camera (intrinsics) of a model.

    Attributes:
        camera_id: COLMAP camera id (>= 1).
        model: COLMAP model name ("PINHOLE", "SIMPLE_RADIAL", ...).
        width, height: image size, pixels.
        params: (P,) COLMAP parameters in COLMAP's order and pixel convention (principal point
            measured from the top-left corner of the image).
    """

    camera_id: int
    model: str
    width: int
    height: int
    params: FloatArray


@dataclass
class ColmapModel:
    """A COLMAP sparse model in NumPy arrays, vslam conventions.

    Attributes:
        cameras: the cameras.
        image_ids: (K,) COLMAP image ids (>= 1).
        image_names: (K,) image file names relative to the image folder.
        image_camera_ids: (K,) camera of each image.
        world_from_cam: (K, 4, 4) pose of each image, metres (or SfM units).
        keypoints: per image, (M_k, 2) 2D points, pixels, vslam convention (origin at the centre
            of the top-left pixel).
        keypoint_point_ids: per image, (M_k,) 3D point id observed by each keypoint, -1 for none.
        point_ids: (P,) 3D point ids (>= 0).
        points: (P, 3) positions, world frame.
        colors: (P, 3) uint8 RGB.
        point_errors: (P,) mean reprojection error of each point, pixels (-1 when unknown).
    """

    cameras: list[ColmapCamera]
    image_ids: NDArray[np.int64]
    image_names: list[str]
    image_camera_ids: NDArray[np.int64]
    world_from_cam: FloatArray
    keypoints: list[FloatArray]
    keypoint_point_ids: list[NDArray[np.int64]]
    point_ids: NDArray[np.int64]
    points: FloatArray
    colors: NDArray[np.uint8]
    point_errors: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def num_observations(self) -> int:
        return int(sum(int((ids >= 0).sum()) for ids in self.keypoint_point_ids))

    @property
    def camera_centers(self) -> FloatArray:
        """(K, 3) camera centres, world frame."""
        return np.asarray(self.world_from_cam)[:, :3, 3].copy()


# ---------------------------------------------------------------------------- conversions
def pinhole_params(fx: float, fy: float, cx: float, cy: float) -> FloatArray:
    """COLMAP PINHOLE parameters (fx, fy, cx, cy) for vslam intrinsics (pixels)."""
    return np.array([fx, fy, cx + PIXEL_OFFSET, cy + PIXEL_OFFSET], dtype=np.float64)


def to_reconstruction(model: ColmapModel) -> pycolmap.Reconstruction:
    """Build a `pycolmap.Reconstruction` (one trivial rig and frame per camera/image).

    Point ids are kept; point errors are computed by pycolmap (`update_point_3d_errors`).

    Raises:
        ValueError: inconsistent sizes, an observation of an unknown point, a point without
            observations.
    """
    k = len(model.image_ids)
    if not (len(model.image_names) == len(model.image_camera_ids) == len(model.keypoints) == k):
        raise ValueError("image ids, names, camera ids and keypoints differ in length")
    if np.asarray(model.world_from_cam).shape != (k, 4, 4):
        raise ValueError(f"world_from_cam must have shape ({k}, 4, 4)")
    rec = pycolmap.Reconstruction()
    for cam in model.cameras:
        camera = pycolmap.Camera(
            camera_id=int(cam.camera_id),
            model=cam.model,
            width=int(cam.width),
            height=int(cam.height),
            params=np.asarray(cam.params, dtype=np.float64),
        )
        if not camera.verify_params():
            raise ValueError(f"camera {cam.camera_id}: {len(cam.params)} params for {cam.model}")
        rec.add_camera_with_trivial_rig(camera)
    tracks: dict[int, pycolmap.Track] = {}
    for i in range(k):
        image_id = int(model.image_ids[i])
        uv = np.asarray(model.keypoints[i], dtype=np.float64).reshape(-1, 2) + PIXEL_OFFSET
        ids = np.asarray(model.keypoint_point_ids[i], dtype=np.int64).reshape(-1)
        if len(ids) != len(uv):
            raise ValueError(f"image {image_id}: {len(ids)} point ids for {len(uv)} keypoints")
        image = pycolmap.Image(
            name=model.image_names[i],
            keypoints=uv,
            camera_id=int(model.image_camera_ids[i]),
            image_id=image_id,
        )
        cam_from_world = invert_se3(np.asarray(model.world_from_cam[i], dtype=np.float64))
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world[:3, :4]))
        for idx in np.flatnonzero(ids >= 0).tolist():
            tracks.setdefault(int(ids[idx]), pycolmap.Track()).add_element(image_id, idx)
    point_ids = np.asarray(model.point_ids, dtype=np.int64).reshape(-1)
    points = np.asarray(model.points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(model.colors, dtype=np.uint8).reshape(-1, 3)
    unknown = set(tracks) - set(point_ids.tolist())
    if unknown:
        raise ValueError(f"observations of {len(unknown)} unknown point id(s), e.g. {min(unknown)}")
    for pid, xyz, rgb in zip(point_ids.tolist(), points, colors, strict=True):
        track = tracks.get(pid)
        if track is None:
            raise ValueError(f"point {pid} has no observation; COLMAP points need a track")
        rec.add_point3D_with_id(pid, pycolmap.Point3D(xyz=xyz, track=track, color=rgb))
    rec.update_point_3d_errors()
    return rec


def from_reconstruction(rec: pycolmap.Reconstruction) -> ColmapModel:
    """The registered images and the 3D points of `rec` as a `ColmapModel` (sorted by id)."""
    cameras = [
        ColmapCamera(
            camera_id=int(cid),
            model=str(cam.model_name),
            width=int(cam.width),
            height=int(cam.height),
            params=np.asarray(cam.params, dtype=np.float64).copy(),
        )
        for cid, cam in sorted(rec.cameras.items())
    ]
    image_ids = sorted(int(i) for i in rec.reg_image_ids())
    names, cam_ids, poses, kps, kp_ids = [], [], [], [], []
    for image_id in image_ids:
        image = rec.image(image_id)
        names.append(str(image.name))
        cam_ids.append(int(image.camera_id))
        cam_from_world = np.eye(4)
        cam_from_world[:3, :4] = image.cam_from_world().matrix()
        poses.append(invert_se3(cam_from_world))
        pts2d = image.points2D
        uv = np.array([p.xy for p in pts2d], dtype=np.float64).reshape(-1, 2) - PIXEL_OFFSET
        ids = np.array(
            [int(p.point3D_id) if p.has_point3D() else -1 for p in pts2d], dtype=np.int64
        )
        kps.append(uv)
        kp_ids.append(ids)
    pids = sorted(int(i) for i in rec.point3D_ids())
    pts = np.array([rec.point3D(i).xyz for i in pids], dtype=np.float64).reshape(-1, 3)
    cols = np.array([rec.point3D(i).color for i in pids], dtype=np.uint8).reshape(-1, 3)
    errs = np.array([rec.point3D(i).error for i in pids], dtype=np.float64)
    return ColmapModel(
        cameras=cameras,
        image_ids=np.asarray(image_ids, dtype=np.int64),
        image_names=names,
        image_camera_ids=np.asarray(cam_ids, dtype=np.int64),
        world_from_cam=np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4),
        keypoints=kps,
        keypoint_point_ids=kp_ids,
        point_ids=np.asarray(pids, dtype=np.int64),
        points=pts,
        colors=cols,
        point_errors=errs,
    )


# ---------------------------------------------------------------------------- files
def write_model(
    model: ColmapModel | pycolmap.Reconstruction,
    folder: str | Path,
    fmt: ModelFormat = "binary",
) -> list[Path]:
    """Write a COLMAP model folder (cameras, images, points3D, frames, rigs); returns the files.

    Raises:
        ValueError: unknown `fmt`.
    """
    if fmt not in MODEL_FILES:
        raise ValueError(f"COLMAP model format must be 'binary' or 'text', got {fmt!r}")
    rec = model if isinstance(model, pycolmap.Reconstruction) else to_reconstruction(model)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    # pycolmap's writers do not report a failed write (a full disk leaves truncated files and
    # a success): write to a temporary folder beside `out`, read the model back, and only
    # then rename the files into place, so a failed export leaves no model that looks whole.
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        if fmt == "binary":
            rec.write_binary(str(tmp))
        else:
            rec.write_text(str(tmp))
        _check_written(rec, tmp, fmt)
        files = []
        for name in MODEL_FILES[fmt]:
            if (tmp / name).is_file():
                os.replace(tmp / name, out / name)
                files.append(out / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("wrote COLMAP %s model %s: %s", fmt, out, rec.summary().replace("\n", " "))
    return files


def _check_written(rec: pycolmap.Reconstruction, folder: Path, fmt: ModelFormat) -> None:
    """OSError unless the model in `folder` reads back with `rec`'s counts (ENOSPC when the
    disk has no space left, which is what truncates pycolmap's files)."""
    full = os.statvfs(folder).f_bavail == 0
    problem = None
    missing = [n for n in MODEL_FILES[fmt][:3] if not (folder / n).is_file()]
    if missing:
        problem = f"{', '.join(missing)} not written"
    elif not full:
        try:
            back = pycolmap.Reconstruction()
            if fmt == "binary":
                back.read_binary(str(folder))
            else:
                back.read_text(str(folder))
        except (RuntimeError, ValueError) as exc:  # pycolmap's errors for a malformed file
            problem = f"it does not read back ({str(exc)[:200]})"
        else:
            counts = (back.num_images(), back.num_points3D(), back.num_cameras())
            if counts != (rec.num_images(), rec.num_points3D(), rec.num_cameras()):
                problem = f"it reads back with other counts {counts}"
    if full or problem is not None:
        code = errno.ENOSPC if full else errno.EIO
        raise OSError(code, f"the COLMAP model was not written whole: {problem or 'disk full'}")


def read_model(folder: str | Path) -> ColmapModel:
    """Read a COLMAP model folder (binary preferred, else text) into a `ColmapModel`.

    Raises:
        ValueError: the folder holds no readable model.
    """
    return from_reconstruction(read_reconstruction(folder))


def read_reconstruction(folder: str | Path) -> pycolmap.Reconstruction:
    """`pycolmap.Reconstruction(folder)` with a clear error for a missing or unreadable model."""
    p = Path(folder)
    if not p.is_dir():
        raise ValueError(f"{p}: COLMAP model folder is missing")
    try:
        return pycolmap.Reconstruction(str(p))
    except Exception as exc:  # pycolmap raises ValueError / RuntimeError subclasses
        raise ValueError(f"{p}: cannot read a COLMAP model: {exc}") from exc


def reconstruction_stats(rec: pycolmap.Reconstruction) -> dict[str, float | int]:
    """Counts and errors of a reconstruction, as pycolmap computes them."""
    return {
        "cameras": int(rec.num_cameras()),
        "images": int(rec.num_images()),
        "registered_images": int(rec.num_reg_images()),
        "points3D": int(rec.num_points3D()),
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
    }


def observation_errors(rec: pycolmap.Reconstruction) -> dict[tuple[int, int], float]:
    """Reprojection error (pixels) of every observation, keyed by (image id, point2D index).

    Uses pycolmap's own projection (`Image.project_point`); a point behind the camera gives inf.
    """
    errors: dict[tuple[int, int], float] = {}
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        for idx, p2d in enumerate(image.points2D):
            if not p2d.has_point3D():
                continue
            proj = image.project_point(rec.point3D(p2d.point3D_id).xyz)
            err = np.inf if proj is None else float(np.linalg.norm(np.asarray(proj) - p2d.xy))
            errors[(int(image_id), idx)] = err
    return errors
