"""An SfM job inside a job worker: `vslam.sfm.run_sfm` (pycolmap) on the uploaded images; a
partial model is published but never counts as a success."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path
from typing import Any

from server.workers.common import (
    EUROC_FILE,
    ParentGone,
    publish_results,
)


def _sfm_error(summary: dict[str, Any]) -> str:
    """The job error of an SfM run that did not register every image."""
    registered, total = summary["registered_images"], summary["total_images"]
    missing = list(summary.get("unregistered_images") or [])
    listed = ", ".join(missing[:8]) + (", ..." if len(missing) > 8 else "")
    if summary["status"] == "incomplete":
        return (
            f"SfM registered only {registered} of {total} images (unregistered: {listed}); "
            "the partial model is kept for download, its summary says complete=false"
        )
    return f"SfM failed: {summary.get('message') or 'no model'}"


def run_sfm_job(task: dict[str, Any], send: Any, should_stop: Any) -> tuple[str, str | None, dict]:
    """Run one SfM job (`vslam.sfm.run_sfm` on the uploaded images); like `run_slam_job`.

    Outcomes: every image registered -> "succeeded". Some or none registered (run_sfm's status
    "incomplete" / "failed") -> "failed" with a message saying how many registered, and
    `partial_results=True`: the results folder (partial model, summary.json with
    `complete: false`) is still published, so it can be downloaded and inspected, but the job
    never counts as succeeded. A stop request -> "canceled" (nothing published).
    """
    from server.options import sfm_options
    from server.uploads import relative_message
    from vslam.io import read_tum, write_euroc
    from vslam.io.atomic import atomic_write
    from vslam.sfm import SfmError, run_sfm

    images = Path(task["sequence"])
    extract_root = Path(task["extract_root"])
    work = Path(task["work_dir"])
    results = Path(task["results_dir"])
    total = int(task.get("frames_total") or 0)
    # run_sfm polls should_stop from its watcher thread and from the mapper's callbacks while
    # progress is sent from the main thread: one lock keeps the pipe's reads and writes whole.
    lock = threading.Lock()
    gone: list[bool] = []

    def on_progress(stage: str, fraction: float) -> None:
        if gone:
            return
        event = {
            "type": "progress",
            "stage": stage,
            "fraction": round(float(fraction), 4),
            "frames_total": total,
        }
        with lock:
            try:
                send(event)
            except ParentGone:  # run_sfm would swallow it; stop() ends the run
                gone.append(True)

    def stop() -> bool:
        if gone:
            return True
        with lock:
            try:
                return bool(should_stop())
            except ParentGone:
                gone.append(True)
                return True

    try:
        summary = run_sfm(
            images, work, progress=on_progress, should_stop=stop, **sfm_options(task["options"])
        )
        if gone:
            raise ParentGone
        status = summary["status"]
        if status == "cancelled":
            return "canceled", None, {"frames_total": total}
        # No server paths in what is served: file names relative to the results folder.
        summary["images_dir"] = images.relative_to(extract_root).as_posix()
        summary["files"] = [
            Path(f).relative_to(work).as_posix() if Path(f).is_relative_to(work) else Path(f).name
            for f in summary.get("files", [])
        ]
        summary.update(job_id=task["job_id"], sequence=task["name"], layout=task["layout"])
        if (work / "trajectory_tum.txt").is_file():
            traj = read_tum(work / "trajectory_tum.txt")
            write_euroc(work / EUROC_FILE, traj.poses, traj.timestamps)
            summary["files"].append(EUROC_FILE)
        text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
        atomic_write(work / "summary.json", lambda p: p.write_text(text))
        publish_results(work, results)
        fields: dict[str, Any] = {
            "frames_done": int(summary["registered_images"]),
            "frames_total": int(summary["total_images"]),
            "fraction": 1.0,
            "stage": "done",
            "landmarks": summary.get("points3D"),
            "summary": summary,
        }
        if status == "complete" and summary.get("complete") is True:
            return "succeeded", None, fields
        fields["partial_results"] = True
        return "failed", _sfm_error(summary), fields
    except SfmError as exc:
        return "failed", relative_message(str(exc), extract_root), {}
    finally:
        shutil.rmtree(work, ignore_errors=True)
