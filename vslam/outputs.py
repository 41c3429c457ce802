"""Writes what `vslam run` produces: trajectories, keyframes, point cloud, map file,
summary.json, moving_objects.json and the report (report.html and its PNGs, `vslam.report`).

Every file is written to a temporary name in the same folder and renamed into place, so a reader
never sees a half-written file.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vslam.config import ConfigError
from vslam.eval import evaluate
from vslam.frames import StereoSequence
from vslam.io import write_kitti, write_ply, write_tum
from vslam.io.atomic import atomic_write
from vslam.mapio import MAP_FILENAME, keyframe_frame_ids, save_map
from vslam.pipeline import PipelineConfig, PipelineResult
from vslam.pipeline.movers import MOVING_OBJECTS_FILE, moving_objects_document
from vslam.pipeline.records import RunRecorder
from vslam.report import REPORT_FILES, write_report

log = logging.getLogger(__name__)

OUTPUT_FILES = (
    "trajectory_tum.txt",
    "trajectory_kitti.txt",
    "keyframes_tum.txt",
    "map.ply",
    "map.npz",
    "summary.json",
    MOVING_OBJECTS_FILE,
)
#: The run report's files (`vslam.report`); report_errors.png only with ground truth.
REPORT_OUTPUT_FILES = REPORT_FILES


def build_summary(
    result: PipelineResult,
    groundtruth: np.ndarray | None = None,
    extra: dict[str, Any] | None = None,
    records: RunRecorder | None = None,
) -> dict[str, Any]:
    """JSON-ready run summary; ATE/RPE/drift when ground truth (N, 4, 4) is given.

    `fps` and `run_fps` are the run rate (frames over the wall time until the map is final),
    `tracking_fps` the tracking rate (frames over the time until the last frame's pose).
    `stereo_calibration` is the disparity offset the front end estimated and applied (px);
    `realtime` is the back-end mode with per-frame latency, back-end lag and update costs
    (`RealtimeStats.record`). With the `records` a `RunRecorder` collected during the run, the
    summary also has `loops` (one entry per loop closure), `relocalization` and
    `moving_objects` (see `RunRecorder.summary`).
    """
    summary: dict[str, Any] = {
        "complete": result.complete,
        "frames": len(result.timestamps),
        "keyframes": len(result.keyframe_indices),
        "landmarks": len(result.landmark_ids),
        "lost_frames": [int(i) for i in result.lost_frames],
        "uninitialized_frames": [int(i) for i in result.uninitialized_frames],
        "fps": round(float(result.fps), 3),
        "run_fps": round(float(result.fps), 3),
        "tracking_fps": round(float(result.tracking_fps), 3),
        "timings_ms_per_frame": {k: round(float(v), 3) for k, v in result.timings_ms.items()},
        "stereo_calibration": result.stereo_calibration,
        "realtime": result.realtime,
    }
    if records is not None:
        summary.update(records.summary())
    if groundtruth is not None:
        gt = np.asarray(groundtruth)
        n = len(result.world_from_cam)
        rows = result.frame_indices  # frames before the map started have no pose
        if n >= 3 and rows.min() >= 0 and rows.max() < len(gt):
            summary["evaluation"] = evaluate(result.world_from_cam, gt[rows], mode="se3")
        else:
            summary["evaluation"] = None
            log.warning("ground truth has %d poses for %d frames; not evaluated", len(gt), n)
    if extra:
        summary.update(extra)
    return summary


def write_map_ply(result: PipelineResult, path: Path) -> None:
    """The finite landmarks of `result` as a binary PLY point cloud, grey level as RGB.

    The `map.ply` of `vslam run` and of `vslam export --format ply`; written atomically.
    """
    finite = np.isfinite(result.landmarks).all(axis=1)
    grey = np.asarray(result.landmark_colors, dtype=np.uint8)[finite]
    colors = np.repeat(grey[:, None], 3, axis=1)
    atomic_write(path, lambda p: write_ply(p, result.landmarks[finite], colors))


def image_name(path: str | Path, root: Path) -> str:
    """`path` relative to the sequence folder `root`, as COLMAP names images: lexically first
    (an image folder that is a symbolic link stays inside `root`), else with links resolved,
    else the absolute path."""
    path = Path(path).absolute()
    for a, b in ((path, root.absolute()), (path.resolve(), root.resolve())):
        if a.is_relative_to(b):
            return a.relative_to(b).as_posix()
    return path.as_posix()


def write_outputs(
    result: PipelineResult,
    out_dir: str | Path,
    groundtruth: np.ndarray | None = None,
    extra: dict[str, Any] | None = None,
    *,
    config: PipelineConfig | None = None,
    image_names: Sequence[str] | None = None,
    records: RunRecorder | None = None,
    sequence: StereoSequence | None = None,
    frame_ms: Sequence[float] | None = None,
    report: bool = True,
) -> dict[str, Any]:
    """Write every output file of a run into `out_dir`; returns the summary dict.

    Besides the trajectories, map.ply and summary.json this writes `map.npz` (`vslam.mapio`:
    keyframes, poses, landmarks, observations, camera and config), which `vslam export` reads,
    and, with `records`, moving_objects.json (`vslam.pipeline.movers.moving_objects_document`:
    every frame's moving objects).

    Args:
        groundtruth: (N, 4, 4) poses to evaluate against (default: `sequence`'s, if any).
        config: the PipelineConfig of the run, stored in map.npz; when None and `extra` names
            a `preset` (as `vslam run` passes), the preset's config is stored (with
            `use_backend=extra["backend"]`), marked `config_source="preset"`; else the
            result's own.
        image_names: (K,) left image file of each keyframe relative to the sequence folder,
            stored in map.npz (used to name the images of a COLMAP export); default: from
            `sequence`'s image files, when it has them.
        sequence: the sequence the run read, for the defaults above.
        records: what a `RunRecorder` subscribed to the run collected: the loops and the
            relocalisation record of summary.json, and the moving objects.
        frame_ms: processing time of every frame, ms, in processing order (the pipeline's
            `realtime.latency_ms`), for the report's timeline.
        report: write report.html and its PNGs (`vslam.report.write_report`; about 0.5 s).
    """
    if sequence is not None:
        if groundtruth is None:
            groundtruth = sequence.groundtruth
        left_paths, root = getattr(sequence, "left_paths", None), getattr(sequence, "root", None)
        if image_names is None and left_paths is not None and root is not None:
            frames = keyframe_frame_ids(result).tolist()
            image_names = [image_name(left_paths[frame], Path(root)) for frame in frames]
    if config is None and not (extra and "preset" in extra):
        config = result.config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses, stamps = result.world_from_cam, result.timestamps
    atomic_write(out / "trajectory_tum.txt", lambda p: write_tum(p, poses, stamps))
    atomic_write(out / "trajectory_kitti.txt", lambda p: write_kitti(p, poses))
    kf = result.keyframe_indices
    atomic_write(out / "keyframes_tum.txt", lambda p: write_tum(p, poses[kf], stamps[kf]))
    write_map_ply(result, out / "map.ply")
    _save_map(result, out, extra, config, image_names)
    summary = build_summary(result, groundtruth, extra, records)
    if records is not None:
        document = moving_objects_document(records.moving_objects)
        atomic_write(
            out / MOVING_OBJECTS_FILE,
            lambda p: p.write_text(json.dumps(document, allow_nan=False) + "\n"),
        )
    atomic_write(
        out / "summary.json",
        lambda p: p.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n"),
    )
    if report:
        gt = None
        if summary.get("evaluation") and groundtruth is not None:
            gt = np.asarray(groundtruth)[result.frame_indices]
        write_report(
            out,
            world_from_cam=poses,
            timestamps=stamps,
            frame_indices=result.frame_indices,
            keyframe_rows=kf,
            summary=summary,
            groundtruth=gt,
            frame_ms=frame_ms,
        )
    return summary


def _save_map(
    result: PipelineResult,
    out: Path,
    extra: dict[str, Any] | None,
    config: PipelineConfig | None,
    image_names: Sequence[str] | None,
) -> None:
    source = "explicit" if config is not None else None
    if config is None and extra and isinstance(extra.get("preset"), str):
        try:
            config = PipelineConfig.preset(extra["preset"])
        except ConfigError:
            config = None
        else:
            if extra.get("backend") is False:
                config = config.with_(use_backend=False)
            source = "preset"
    save_map(
        out / MAP_FILENAME,
        result,
        config=config,
        image_names=image_names,
        extra=extra,
        config_source=source,
    )
