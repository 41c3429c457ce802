"""Exports of a `vslam run` output folder: COLMAP model, PLY point cloud, TUM / KITTI trajectory.

Everything is read from the run's map file (`map.npz`, `vslam.mapio`), which `write_outputs`
writes next to summary.json; nothing else in the folder is needed.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

import numpy as np

from vslam.export.colmap import DEFAULT_MAX_REPROJECTION_ERROR, ColmapFormat, export_colmap
from vslam.frames import StereoSequence
from vslam.io import write_kitti, write_tum
from vslam.io.atomic import atomic_write
from vslam.mapio import MAP_FILENAME, MapFormatError, SavedMap, load_map
from vslam.outputs import write_map_ply

log = logging.getLogger(__name__)

ExportFormat = Literal["colmap", "ply", "tum", "kitti"]
EXPORT_FORMATS: tuple[str, ...] = ("colmap", "ply", "tum", "kitti")


class ExportError(ValueError):
    """An export cannot be made (missing run output, unknown format, ...)."""


def export_ply(saved: SavedMap, path: str | Path) -> Path:
    """Landmarks (finite ones) as a binary PLY with grey RGB colours; returns the path."""
    out = Path(path)
    write_map_ply(saved.result, out)
    return out


def export_tum(saved: SavedMap, path: str | Path, keyframes_only: bool = False) -> Path:
    """Trajectory (every frame, or the keyframes) in TUM format; returns the path."""
    r = saved.result
    rows = np.asarray(r.keyframe_indices) if keyframes_only else slice(None)
    out = Path(path)
    atomic_write(out, lambda p: write_tum(p, r.world_from_cam[rows], r.timestamps[rows]))
    return out


def export_kitti(saved: SavedMap, path: str | Path) -> Path:
    """Trajectory of every frame in KITTI format (12 numbers a line); returns the path."""
    out = Path(path)
    atomic_write(out, lambda p: write_kitti(p, saved.result.world_from_cam))
    return out


def open_run_sequence(saved: SavedMap) -> StereoSequence | None:
    """Reopen the sequence a map was made from (`info["extra"]["sequence_resolved"]`, else
    `["sequence"]`), if still there.

    Returns None (and logs why) when the path is unknown, gone, unreadable, shorter than the
    map or calibrated differently.
    """
    from vslam.io import SequenceError, open_sequence

    extra = saved.info.get("extra") or {}
    path = extra.get("sequence_resolved") or extra.get("sequence")
    if not path:
        log.info("the map does not record its sequence folder")
        return None
    try:
        seq = open_sequence(Path(path))
    except (SequenceError, OSError, ValueError) as exc:
        log.warning("cannot reopen the run's sequence %s: %s", path, exc)
        return None
    cam, mine = seq.camera.left, saved.result.camera.left
    ids = saved.keyframe_frame_ids
    last = int(ids.max()) if ids is not None and len(ids) else -1
    if (cam.width, cam.height, cam.fx) != (mine.width, mine.height, mine.fx) or last >= len(seq):
        log.warning("sequence %s no longer matches the map (camera or length)", path)
        return None
    return seq


def keyframe_image_names(saved: SavedMap, sequence: StereoSequence | None) -> list[str] | None:
    """Names of the keyframes' left images relative to the sequence folder, when known."""
    if saved.image_names is not None:
        return list(saved.image_names)
    if sequence is None or not hasattr(sequence, "left_paths"):
        return None
    root = Path(getattr(sequence, "root", ""))
    paths = sequence.left_paths  # type: ignore[attr-defined]
    names = []
    for frame_id in np.asarray(saved.keyframe_frame_ids).tolist():
        p = Path(paths[int(frame_id)])
        try:
            names.append(p.relative_to(root).as_posix())
        except ValueError:
            names.append(p.name)
    return names


def export_run(
    run_dir: str | Path,
    fmt: ExportFormat,
    out_dir: str | Path,
    *,
    colmap_format: ColmapFormat = "binary",
    copy_images: bool = False,
    max_reprojection_error: float | None = DEFAULT_MAX_REPROJECTION_ERROR,
    min_track_length: int = 1,
    progress: bool = False,
) -> dict[str, Any]:
    """Export the output folder of `vslam run` in one format.

    Args:
        run_dir: the run's output folder (must hold map.npz) or a map file.
        fmt: "colmap" (out_dir/sparse/0), "ply" (out_dir/map.ply), "tum"
            (out_dir/trajectory_tum.txt and keyframes_tum.txt), "kitti"
            (out_dir/trajectory_kitti.txt).
        out_dir: destination folder (created).
        colmap_format: "binary", "text" or "both".
        copy_images: COLMAP only: also write the rectified left keyframe images to
            out_dir/images (needs the run's sequence folder to still exist).
        max_reprojection_error, min_track_length: COLMAP observation filters (see
            `vslam.export.colmap.build_colmap_model`).
        progress: tqdm bar while copying images.
    Returns:
        a JSON-ready report: format, files, and for COLMAP the counts and mean reprojection error.
    Raises:
        ExportError: missing map file, unknown format, images requested but not available.
        MapFormatError: the map file is corrupt or foreign.
    """
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; choose one of {list(EXPORT_FORMATS)}")
    src = Path(run_dir)
    map_path = src / MAP_FILENAME if src.is_dir() else src
    if not map_path.is_file():
        raise ExportError(
            f"{map_path}: no map file; export reads the {MAP_FILENAME} that `vslam run` writes "
            "(re-run the sequence with this vslam version)"
        )
    saved = load_map(map_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"format": fmt, "source": str(map_path)}
    if fmt == "ply":
        report["files"] = [str(export_ply(saved, out / "map.ply"))]
    elif fmt == "tum":
        files = [export_tum(saved, out / "trajectory_tum.txt")]
        try:
            files.append(export_tum(saved, out / "keyframes_tum.txt", keyframes_only=True))
        except OSError:
            files[0].unlink(missing_ok=True)  # both or neither: no export that looks whole
            raise
        report["files"] = [str(f) for f in files]
    elif fmt == "kitti":
        report["files"] = [str(export_kitti(saved, out / "trajectory_kitti.txt"))]
    else:
        sequence = open_run_sequence(saved) if copy_images or saved.image_names is None else None
        if copy_images and sequence is None:
            raise ExportError(
                "--copy-images needs the run's sequence folder "
                f"({(saved.info.get('extra') or {}).get('sequence', 'not recorded')}), "
                "which cannot be opened"
            )
        export = export_colmap(
            saved,
            out,
            fmt=colmap_format,
            image_names=keyframe_image_names(saved, sequence),
            sequence=sequence if copy_images else None,
            max_reprojection_error=max_reprojection_error,
            min_track_length=min_track_length,
            progress=progress,
        )
        report.update(export.summary())
    return report


__all__ = [
    "EXPORT_FORMATS",
    "ExportError",
    "ExportFormat",
    "MapFormatError",
    "export_kitti",
    "export_ply",
    "export_run",
    "export_tum",
    "keyframe_image_names",
    "open_run_sequence",
]
