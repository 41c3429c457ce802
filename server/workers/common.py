"""What every worker process shares: the start-up, the "server is gone" signal, the JSON of
pipeline events, and publishing a results folder in one step."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import tempfile
import traceback
import zipfile
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from server.logs import redact_root_handlers

log = logging.getLogger(__name__)

#: Written next to what `vslam.outputs.write_outputs` writes (`OUTPUT_FILES`).
EUROC_FILE = "trajectory_euroc.csv"
RESULTS_ZIP = "results.zip"
#: The saved map a SLAM job starts from, in the job's folder (uploaded, or an earlier job's).
START_MAP = "start_map.npz"


def map_label(options: dict[str, Any]) -> str:
    """How messages and the summary name the start map of a job with these options."""
    job_id = options.get("map_job_id")
    return f"the map of job {job_id}" if job_id else "the uploaded map"


class ParentGone(Exception):
    """The server process is gone (pipe broken or re-parented)."""


def init_process(log_level: str) -> None:
    """Set up a freshly spawned worker: logging at `log_level`, SIGINT ignored."""
    # Ctrl-C in a terminal goes to the whole process group: the server handles it and stops us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(
        level=getattr(logging, log_level.upper(), logging.INFO),
        format="%(levelname)s %(name)s[%(process)d]: %(message)s",
    )
    redact_root_handlers()


def next_message(conn: Connection, parent: int) -> tuple | None:
    """The next message from the server (the pipe is polled every second); None once the pipe
    is closed or the server (`parent`, a pid) is gone."""
    while True:
        try:
            if conn.poll(1.0):
                return conn.recv()
        except (EOFError, OSError):
            return None
        if os.getppid() != parent:
            return None


def pose_payload(world_from_cam: np.ndarray | None, timestamp: float) -> dict[str, Any]:
    """A pose as a 4x4 nested list (world_from_cam) and as a TUM row (both None without a
    pose: a frame before the map started)."""
    from vslam.geometry import quat_xyzw_from_matrix

    if world_from_cam is None:
        return {"world_from_cam": None, "tum": None}
    T = np.asarray(world_from_cam, dtype=np.float64)
    q = quat_xyzw_from_matrix(T[:3, :3])
    t = T[:3, 3]
    return {
        "world_from_cam": T.tolist(),
        "tum": [float(timestamp), *map(float, t), *map(float, q)],
    }


def _poses_payload(poses: dict[int, np.ndarray]) -> dict[str, list]:
    """{str(frame index): 4x4 nested list world_from_cam}, in frame order."""
    return {str(k): np.asarray(v, dtype=np.float64).tolist() for k, v in sorted(poses.items())}


def event_payload(event: object) -> dict[str, Any] | None:
    """JSON-ready dict of a pipeline event (None for events not forwarded).

    Its `type`: pose (FrameTracked), keyframe, map, lost, loop_closed, relocalized,
    relocalization_failed, moving_objects, backend_restarted (see the README's "Service"
    section for every field).
    """
    from vslam.pipeline import (
        BackendRestarted,
        FrameTracked,
        KeyframeAdded,
        LoopClosed,
        MapUpdated,
        MovingObjects,
        RelocalizationFailed,
        Relocalized,
        TrackingLost,
    )
    from vslam.pipeline.movers import moving_objects_record
    from vslam.pipeline.records import loop_record

    if isinstance(event, FrameTracked):
        return {
            "type": "pose",
            "index": int(event.index),
            "timestamp": float(event.timestamp),
            "status": event.status,
            "keyframe": bool(event.is_keyframe),
            "inliers": int(event.num_inliers),
            "fps": float(event.fps),
            **pose_payload(event.world_from_cam, event.timestamp),
        }
    if isinstance(event, KeyframeAdded):
        return {
            "type": "keyframe",
            "index": int(event.index),
            "observations": int(event.num_observations),
            "new_landmarks": len(event.new_landmark_ids),
            "world_from_cam": np.asarray(event.world_from_cam).tolist(),
        }
    if isinstance(event, MapUpdated):
        return {
            "type": "map",
            "keyframes": _poses_payload(event.keyframe_poses),
            "active_landmarks": len(event.landmark_ids),
            "update_ms": float(event.update_ms),
        }
    if isinstance(event, TrackingLost):
        return {
            "type": "lost",
            "index": int(event.index),
            "timestamp": float(event.timestamp),
            "reason": event.reason,
        }
    if isinstance(event, LoopClosed):
        return {
            "type": "loop_closed",
            **loop_record(event),
            "keyframes": _poses_payload(event.keyframe_poses),
        }
    if isinstance(event, Relocalized):
        return {
            "type": "relocalized",
            "index": int(event.index),
            "timestamp": float(event.timestamp),
            "match_frame": int(event.match_index),
            "inliers": int(event.num_inliers),
            "attempts": int(event.attempts),
            **pose_payload(event.world_from_cam, event.timestamp),
        }
    if isinstance(event, RelocalizationFailed):
        return {
            "type": "relocalization_failed",
            "index": int(event.index),
            "timestamp": float(event.timestamp),
            "attempts": int(event.attempts),
            "reason": event.reason,
        }
    if isinstance(event, MovingObjects):
        return {"type": "moving_objects", **moving_objects_record(event)}
    if isinstance(event, BackendRestarted):
        return {
            "type": "backend_restarted",
            "index": int(event.index),
            "reason": event.reason,
            "keyframes": int(event.keyframes),
            "restarts": int(event.restarts),
        }
    return None


def zip_results(folder: Path) -> None:
    """results.zip of every result file (subfolders too, e.g. an SfM job's `sparse/0/`), written
    under a temporary name then renamed. Hidden files and folders are left out."""
    files = sorted(
        p
        for p in folder.rglob("*")
        if p.is_file()
        and not any(part.startswith(".") for part in p.relative_to(folder).parts)
        and p.relative_to(folder).as_posix() != RESULTS_ZIP
    )
    fd, tmp = tempfile.mkstemp(prefix=".results.", suffix=".zip", dir=folder)
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for path in files:
                zf.write(path, arcname=path.relative_to(folder).as_posix())
        os.replace(tmp, folder / RESULTS_ZIP)
    finally:
        Path(tmp).unlink(missing_ok=True)


def publish_results(work: Path, results: Path) -> None:
    """Zip `work` and rename it to `results` (which then appears complete, in one step)."""
    zip_results(work)
    if results.exists():
        shutil.rmtree(results)
    os.replace(work, results)


def internal_failure(job_id: str, exc: Exception, job_root: Path) -> tuple[str, str, dict]:
    """The (state, error, fields) of a job that hit an unexpected error (logged with its trace;
    paths in the message are made relative to the job folder). A full disk is not an internal
    error: the job fails with "disk full: ..." (logged without a trace)."""
    from server.resources import disk_full_message
    from server.uploads import relative_message

    full = disk_full_message(exc)
    if full is not None:
        log.error("job %s failed: %s", job_id, full)
        return "failed", full, {}
    log.error("job %s failed:\n%s", job_id, traceback.format_exc())
    message = relative_message(f"{type(exc).__name__}: {exc}", job_root)
    return "failed", f"internal error: {message}", {}
