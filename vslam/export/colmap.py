"""COLMAP export of a vslam run: keyframes become images, landmarks become 3D points.

Layout written under `out_dir` (the layout gsplat, nerfstudio and COLMAP itself read)::

    out_dir/sparse/0/{cameras,images,points3D,frames,rigs}.{bin,txt}
    out_dir/images/<image name>          (only with a sequence to read the images from)

One PINHOLE camera (the rectified left camera); one image per keyframe, posed with its optimised
`world_from_cam`; its 2D points are the left-image measurements (uL, v) of the keyframe's stereo
observations; one 3D point per landmark that keeps at least `min_track_length` observations.
Observations kept: the landmark is in the final map (`landmark_ids`, finite), in front of the
camera, observed once per image, and (by default) reprojects within `max_reprojection_error`
pixels -- the front end's keyframe observations include some the back end later gated.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from vslam.export.colmap_adapter import (
    ColmapCamera,
    ColmapModel,
    pinhole_params,
    to_reconstruction,
    write_model,
)
from vslam.frames import StereoSequence
from vslam.geometry.se3 import invert_se3, transform_points
from vslam.io.atomic import atomic_write
from vslam.mapio import SavedMap, keyframe_frame_ids
from vslam.pipeline import PipelineResult
from vslam.types import FloatArray

log = logging.getLogger(__name__)

ColmapFormat = Literal["binary", "text", "both"]

#: COLMAP's own observation filter default (IncrementalMapperOptions.filter_max_reproj_error)
DEFAULT_MAX_REPROJECTION_ERROR = 4.0


@dataclass
class ColmapExport:
    """What `export_colmap` / `build_colmap_model` produced.

    Attributes:
        model: the model written (NumPy mirror, vslam pixel convention).
        errors: per image, (M_k,) reprojection error of each written observation, pixels,
            computed by vslam's camera model (in the same order as the image's 2D points).
        mean_reprojection_error_px: mean of all `errors` (over observations).
        mean_point_error_px: COLMAP's "mean reprojection error": the mean over 3D points of each
            point's mean track error (`Reconstruction.compute_mean_reprojection_error`).
        stats: counts: observations seen / kept / dropped by reason, points, images.
        frame_ids: (K,) frame index of each image (image id k + 1 is keyframe k).
        folder: the model folder (`out_dir/sparse/0`), None when only built.
        files: the files written.
    """

    model: ColmapModel
    errors: list[FloatArray]
    mean_reprojection_error_px: float
    mean_point_error_px: float
    stats: dict[str, int]
    frame_ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    folder: Path | None = None
    files: list[Path] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready description."""
        return {
            "folder": None if self.folder is None else str(self.folder),
            "files": [str(f) for f in self.files],
            "mean_reprojection_error_px": self.mean_reprojection_error_px,
            "mean_point_error_px": self.mean_point_error_px,
            **self.stats,
        }


def default_image_name(frame_id: int) -> str:
    """Image name used when the map does not know the keyframe's file: `000042.png`."""
    return f"{int(frame_id):06d}.png"


def build_colmap_model(
    source: SavedMap | PipelineResult,
    *,
    image_names: Sequence[str] | None = None,
    max_reprojection_error: float | None = DEFAULT_MAX_REPROJECTION_ERROR,
    min_track_length: int = 1,
) -> ColmapExport:
    """The COLMAP model of a run (nothing written).

    Args:
        source: a loaded map (`vslam.mapio.load_map`) or a PipelineResult.
        image_names: (K,) name of each keyframe's image; default: the map's `image_names`, else
            `default_image_name(frame index)`.
        max_reprojection_error: drop observations reprojecting further than this, pixels
            (None keeps every observation in front of the camera).
        min_track_length: drop points observed by fewer keyframes (1 keeps single-view stereo
            points, whose depth comes from the stereo pair).
    Raises:
        ValueError: image_names of the wrong length, min_track_length < 1.
    """
    if min_track_length < 1:
        raise ValueError(f"min_track_length must be >= 1, got {min_track_length}")
    result = source.result if isinstance(source, SavedMap) else source
    if isinstance(source, SavedMap):
        frame_ids = np.asarray(source.keyframe_frame_ids, dtype=np.int64)
    else:
        frame_ids = keyframe_frame_ids(result)
    rows = np.asarray(result.keyframe_indices, dtype=np.int64)
    k = len(rows)
    if image_names is None and isinstance(source, SavedMap):
        image_names = source.image_names
    names = (
        [str(n) for n in image_names]
        if image_names is not None
        else [default_image_name(f) for f in frame_ids.tolist()]
    )
    if len(names) != k:
        raise ValueError(f"{len(names)} image names for {k} keyframes")
    if len(set(names)) != k:
        raise ValueError("image names must be unique")

    lm_ids = np.asarray(result.landmark_ids, dtype=np.int64)
    lm = np.asarray(result.landmarks, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(lm).all(axis=1)
    row_of = {int(i): r for r, i in enumerate(lm_ids.tolist()) if finite[r]}
    pin = result.camera.left
    stats = {
        "keyframes": k,
        "observations_in_map": 0,
        "dropped_not_in_map": 0,
        "dropped_behind_camera": 0,
        "dropped_duplicate": 0,
        "dropped_reprojection": 0,
        "dropped_short_track": 0,
    }
    per_image: list[tuple[NDArray[np.int64], FloatArray, FloatArray]] = []
    for row, frame_id in zip(rows.tolist(), frame_ids.tolist(), strict=True):
        ids, meas = result.keyframe_observations.get(
            int(frame_id), (np.zeros(0, np.int64), np.zeros((0, 3)))
        )
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        meas = np.asarray(meas, dtype=np.float64).reshape(-1, 3)
        stats["observations_in_map"] += len(ids)
        in_map = np.array([int(i) in row_of for i in ids.tolist()], dtype=bool)
        stats["dropped_not_in_map"] += int((~in_map).sum())
        ids, uv = ids[in_map], meas[in_map][:, [0, 2]]
        _, first = np.unique(ids, return_index=True)
        unique = np.zeros(len(ids), dtype=bool)
        unique[first] = True
        stats["dropped_duplicate"] += int((~unique).sum())
        ids, uv = ids[unique], uv[unique]
        xyz = lm[[row_of[int(i)] for i in ids.tolist()]].reshape(-1, 3)
        cam_from_world = invert_se3(np.asarray(result.world_from_cam[row], dtype=np.float64))
        p_cam = transform_points(cam_from_world, xyz)
        front = (p_cam[:, 2] > 0) & np.isfinite(uv).all(axis=1)
        stats["dropped_behind_camera"] += int((~front).sum())
        ids, uv, p_cam = ids[front], uv[front], p_cam[front]
        err = np.linalg.norm(pin.project(p_cam) - uv, axis=1) if len(ids) else np.zeros(0)
        if max_reprojection_error is not None:
            ok = err <= max_reprojection_error
            stats["dropped_reprojection"] += int((~ok).sum())
            ids, uv, err = ids[ok], uv[ok], err[ok]
        per_image.append((ids, uv, err))

    all_ids = np.concatenate([p[0] for p in per_image]) if per_image else np.zeros(0, np.int64)
    track_ids, track_len = np.unique(all_ids, return_counts=True)
    long_enough = set(track_ids[track_len >= min_track_length].tolist())
    keypoints, kp_ids, errors = [], [], []
    for ids, uv, err in per_image:
        keep = np.array([int(i) in long_enough for i in ids.tolist()], dtype=bool)
        stats["dropped_short_track"] += int((~keep).sum())
        keypoints.append(uv[keep])
        kp_ids.append(ids[keep])
        errors.append(err[keep])
    point_ids = np.array(sorted(long_enough), dtype=np.int64)
    rows_pts = np.array([row_of[int(i)] for i in point_ids.tolist()], dtype=np.int64)
    grey = np.asarray(result.landmark_colors, dtype=np.uint8)[rows_pts]
    model = ColmapModel(
        cameras=[
            ColmapCamera(
                camera_id=1,
                model="PINHOLE",
                width=int(pin.width),
                height=int(pin.height),
                params=pinhole_params(pin.fx, pin.fy, pin.cx, pin.cy),
            )
        ],
        image_ids=np.arange(1, k + 1, dtype=np.int64),
        image_names=names,
        image_camera_ids=np.ones(k, dtype=np.int64),
        world_from_cam=np.asarray(result.world_from_cam, dtype=np.float64)[rows].reshape(-1, 4, 4),
        keypoints=keypoints,
        keypoint_point_ids=kp_ids,
        point_ids=point_ids,
        points=lm[rows_pts].reshape(-1, 3),
        colors=np.repeat(grey[:, None], 3, axis=1),
    )
    flat = np.concatenate(errors) if errors else np.zeros(0)
    flat_ids = np.concatenate(kp_ids) if kp_ids else np.zeros(0, np.int64)
    stats["observations"] = int(len(flat))
    stats["points3D"] = int(len(point_ids))
    stats["images"] = k
    mean = float(flat.mean()) if len(flat) else float("nan")
    point_mean = float("nan")
    if len(flat):
        _, inverse, counts = np.unique(flat_ids, return_inverse=True, return_counts=True)
        point_mean = float((np.bincount(inverse, weights=flat) / counts).mean())
    return ColmapExport(
        model=model,
        errors=errors,
        mean_reprojection_error_px=mean,
        mean_point_error_px=point_mean,
        stats=stats,
        frame_ids=frame_ids,
    )


def export_colmap(
    source: SavedMap | PipelineResult,
    out_dir: str | Path,
    *,
    fmt: ColmapFormat = "binary",
    image_names: Sequence[str] | None = None,
    sequence: StereoSequence | None = None,
    max_reprojection_error: float | None = DEFAULT_MAX_REPROJECTION_ERROR,
    min_track_length: int = 1,
    progress: bool = False,
) -> ColmapExport:
    """Write the COLMAP model of a run to `out_dir/sparse/0` (and images to `out_dir/images`).

    Args:
        source: a loaded map or a PipelineResult.
        out_dir: project folder (created).
        fmt: "binary" (.bin), "text" (.txt) or "both" (both sets in the same folder; COLMAP
            reads the binary one).
        image_names: see `build_colmap_model`.
        sequence: the run's sequence; when given, the rectified left image of every keyframe is
            written to `out_dir/images/<name>` (the images the model's camera describes).
        max_reprojection_error, min_track_length: see `build_colmap_model`.
        progress: tqdm bar while writing images.
    Returns:
        the export, with `folder` and `files` set.
    """
    if fmt not in ("binary", "text", "both"):
        raise ValueError(f"COLMAP format must be 'binary', 'text' or 'both', got {fmt!r}")
    export = build_colmap_model(
        source,
        image_names=image_names,
        max_reprojection_error=max_reprojection_error,
        min_track_length=min_track_length,
    )
    folder = Path(out_dir) / "sparse" / "0"
    rec = to_reconstruction(export.model)
    files: list[Path] = []
    for f in ("binary", "text") if fmt == "both" else (fmt,):
        files += write_model(rec, folder, f)  # type: ignore[arg-type]
    if sequence is not None:
        result = source.result if isinstance(source, SavedMap) else source
        files += _write_images(
            sequence, result, export, Path(out_dir) / "images", progress=progress
        )
    export.folder = folder
    export.files = files
    log.info(
        "COLMAP export %s: %d images, %d points, %d observations, mean reprojection %.4f px "
        "(per point %.4f px)",
        folder,
        export.stats["images"],
        export.stats["points3D"],
        export.stats["observations"],
        export.mean_reprojection_error_px,
        export.mean_point_error_px,
    )
    return export


def _write_images(
    sequence: StereoSequence,
    result: PipelineResult,
    export: ColmapExport,
    folder: Path,
    *,
    progress: bool,
) -> list[Path]:
    """Write the rectified left image of every keyframe as `folder/<image name>`."""
    import cv2

    cam, seq_cam = result.camera.left, sequence.camera.left
    if (cam.width, cam.height) != (seq_cam.width, seq_cam.height) or cam.fx != seq_cam.fx:
        raise ValueError(
            f"sequence {sequence.name!r} has a different camera ({seq_cam.width}x{seq_cam.height}"
            f", fx {seq_cam.fx}) from the map's ({cam.width}x{cam.height}, fx {cam.fx})"
        )
    frame_ids = export.frame_ids.tolist()
    iterator = zip(frame_ids, export.model.image_names, strict=True)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, total=len(frame_ids), unit="image", desc="images")
    written = []
    for frame_id, name in iterator:
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        left = sequence.frame(int(frame_id)).left
        ok, encoded = cv2.imencode(path.suffix or ".png", left)
        if not ok:
            raise OSError(f"{path}: cannot write image (unsupported extension?)")
        # Encoded here and written by Python (which reports a full disk; cv2.imwrite may not),
        # to a temporary name renamed into place.
        data = encoded.tobytes()
        atomic_write(path, lambda tmp, data=data: tmp.write_bytes(data))
        written.append(path)
    return written
