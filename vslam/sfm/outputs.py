"""The files of an SfM run: trajectories, point cloud, COLMAP model and summary fields.

`write_results` writes the largest reconstruction pycolmap built to the output folder:

    out_dir/trajectory_tum.txt     registered images in name order; timestamp = image index
    out_dir/trajectory_kitti.txt   the same poses, KITTI format
    out_dir/map.ply                3D points with the colours pycolmap extracted
    out_dir/sparse/0/*.bin|txt     the COLMAP model (cameras, images, points3D, frames, rigs)

and returns the summary fields that describe it (`run_sfm` adds the rest and writes
summary.json). Every conversion of pycolmap's types goes through `vslam.export.colmap_adapter`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from vslam.export.colmap_adapter import (
    MODEL_FILES,
    from_reconstruction,
    reconstruction_stats,
    write_model,
)
from vslam.io import write_kitti, write_ply, write_tum
from vslam.io.atomic import atomic_write

#: Files `run_sfm` writes directly in out_dir (the model goes to out_dir/sparse/0).
SFM_OUTPUT_FILES: tuple[str, ...] = (
    "trajectory_tum.txt",
    "trajectory_kitti.txt",
    "map.ply",
    "summary.json",
)


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def remove_stale(out: Path) -> None:
    """Delete the files an earlier `run_sfm` wrote to `out` (so no stale result survives)."""
    for name in SFM_OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    model_dir = out / "sparse" / "0"
    for names in MODEL_FILES.values():
        for name in names:
            (model_dir / name).unlink(missing_ok=True)


def cancelled_summary(names: list[str], timings: dict[str, float]) -> dict[str, Any]:
    """The summary fields of a run stopped by a stop request (nothing written)."""
    done = ", ".join(timings) or "nothing"
    return {
        "status": "cancelled",
        "complete": False,
        "cancelled": True,
        "registered_images": 0,
        "unregistered_images": list(names),
        "message": f"cancelled (finished stages: {done}); no model written",
        "files": [],
    }


def write_results(
    recs: dict[int, pycolmap.Reconstruction],
    names: list[str],
    features: dict[str, int],
    unread: dict[str, str],
    out: Path,
    model_format: str,
) -> dict[str, Any]:
    """Write the largest of `recs` (trajectories, PLY, COLMAP model) to `out`; return the
    summary fields describing it, and why each image in `names` that is not in it is missing.

    `features` counts keypoints per image in the database; `unread` gives the reason for each
    image pycolmap did not import.
    """
    sizes = sorted((int(r.num_reg_images()) for r in recs.values()), reverse=True)
    base: dict[str, Any] = {"cancelled": False, "num_models": len(recs), "model_sizes": sizes}
    reasons: dict[str, str] = dict(unread)
    for name in names:
        if name in features and features[name] == 0:
            reasons[name] = "no features extracted"
    if not recs or sizes[0] == 0:
        for name in names:
            reasons.setdefault(name, "not registered (no reconstruction could be initialised)")
        return {
            **base,
            "status": "failed",
            "complete": False,
            "registered_images": 0,
            "unregistered_images": list(names),
            "unregistered_reasons": reasons,
            "message": (
                f"pycolmap could not reconstruct any of the {len(names)} images (no image pair "
                "with enough matches and parallax: identical views, pure forward motion or too "
                "little overlap); no model written"
            ),
            "mean_reprojection_error_px": None,
            "files": [],
        }
    best = max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    model = from_reconstruction(best)
    registered = set(model.image_names)
    others = {  # image name -> index of the smaller model that registered it
        str(r.image(j).name): i for i, r in recs.items() if r is not best for j in r.reg_image_ids()
    }
    for name in names:
        if name in registered:
            continue
        if name in others:
            reasons.setdefault(
                name, f"registered only in a separate smaller model ({others[name]})"
            )
        else:
            reasons.setdefault(name, "not registered (too few verified matches to the model)")
    unregistered = [n for n in names if n not in registered]
    index_of = {n: i for i, n in enumerate(names)}
    order = sorted(range(len(model.image_names)), key=lambda i: index_of[model.image_names[i]])
    poses = model.world_from_cam[order]
    stamps = np.array([float(index_of[model.image_names[i]]) for i in order])
    files: list[Path] = []
    atomic_write(out / "trajectory_tum.txt", lambda p: write_tum(p, poses, stamps))
    atomic_write(out / "trajectory_kitti.txt", lambda p: write_kitti(p, poses))
    files += [out / "trajectory_tum.txt", out / "trajectory_kitti.txt"]
    finite = np.isfinite(model.points).all(axis=1)
    atomic_write(
        out / "map.ply", lambda p: write_ply(p, model.points[finite], model.colors[finite])
    )
    files.append(out / "map.ply")
    for fmt in ("binary", "text") if model_format == "both" else (model_format,):
        files += write_model(best, out / "sparse" / "0", fmt)  # type: ignore[arg-type]
    stats = reconstruction_stats(best)
    complete = not unregistered
    if complete:
        message = f"all {len(names)} images registered"
    else:
        message = (
            f"INCOMPLETE: only {len(registered)} of {len(names)} images registered; the model "
            f"covers part of the set ({len(unregistered)} unregistered: "
            f"{', '.join(unregistered[:5])}{', ...' if len(unregistered) > 5 else ''})"
        )
        if len(recs) > 1:
            message += f"; pycolmap built {len(recs)} separate models, the largest is written"
    cameras = [
        {
            "camera_id": c.camera_id,
            "model": c.model,
            "width": c.width,
            "height": c.height,
            "params": [float(v) for v in c.params],
        }
        for c in model.cameras
    ]
    return {
        **base,
        "status": "complete" if complete else "incomplete",
        "complete": complete,
        "registered_images": len(registered),
        "unregistered_images": unregistered,
        "unregistered_reasons": {n: reasons[n] for n in unregistered},
        "message": message,
        "points3D": stats["points3D"],
        "observations": stats["observations"],
        "mean_track_length": _finite_or_none(stats["mean_track_length"]),
        "mean_reprojection_error_px": _finite_or_none(stats["mean_reprojection_error_px"]),
        "cameras": cameras,
        "scale": "arbitrary (monocular SfM; COLMAP's gauge)",
        "trajectory_rows": "registered images in name order; TUM timestamp = image index",
        "files": [str(f) for f in files],
    }


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write `data` as indented JSON, atomically (NaN is an error: use None)."""
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    atomic_write(path, lambda p: p.write_text(text))
