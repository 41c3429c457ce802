"""A SLAM job inside a job worker: the pipeline over the uploaded sequence, with its live
browser viewer, then the results written and published."""

from __future__ import annotations

import logging
import shutil
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from server.workers.common import (
    EUROC_FILE,
    ParentGone,
    event_payload,
    map_label,
    publish_results,
)

log = logging.getLogger(__name__)


ViewerNotice = Callable[[str | None, str | None], None]


def _start_live_viewer(
    pipeline: Any, seq: Any, settings: dict[str, Any], label: str, on_viewer: ViewerNotice
) -> tuple[Any, Any]:
    """(viewer or None, frames to run): a live viewer subscribed to `pipeline`, its URL sent
    with `on_viewer(url, None)`. A viewer that cannot start never fails the job: it runs
    without one and `on_viewer(None, reason)` says why."""
    try:
        from vslam.viewer import ViewerConfig, live_viewer

        config = ViewerConfig(host=settings["host"], port=0, label=label)
        viewer, frames = live_viewer(pipeline, seq, config)
    except Exception as exc:
        log.warning("live viewer did not start: %s", traceback.format_exc())
        on_viewer(None, f"{type(exc).__name__}: {exc}")
        return None, seq
    try:
        on_viewer(str(viewer.url), None)
    except BaseException:
        viewer.close()
        raise
    return viewer, frames


def _show_result(viewer: Any, result: Any) -> bool:
    """Queue a complete run's final result (optimised poses) in the live viewer; True if done.
    The publisher thread draws it while the results are written."""
    try:
        viewer.show_result(result)
        return True
    except Exception:
        log.warning("live viewer: show_result failed:\n%s", traceback.format_exc())
        return False


def _close_live_viewer(viewer: Any, flush: bool, on_viewer: ViewerNotice) -> None:
    """Push the final state (`flush`), tell the server the viewer closes, close it.
    Never raises (it runs in a `finally`)."""
    try:
        if flush:
            viewer.sync()
    except Exception:
        log.warning("live viewer: final update failed:\n%s", traceback.format_exc())
    try:
        on_viewer(None, "closed")
    except ParentGone:
        pass  # the job loop notices it too
    finally:
        try:
            viewer.close()
        except Exception:
            log.warning("live viewer: close failed:\n%s", traceback.format_exc())


def _no_viewer(url: str | None, note: str | None) -> None:
    pass


def run_slam_job(
    task: dict[str, Any], send: Any, should_stop: Any, on_viewer: ViewerNotice | None = None
) -> tuple[str, str | None, dict]:
    """Run one SLAM job; returns (state, error, fields). `send(event_dict)` forwards events.

    task keys: job_id, attempt, mode, sequence (folder), extract_root (where the zip was
    extracted), work_dir, results_dir, options (JobOptions dict), preset, layout, name,
    frames_total, start_map (None, or the saved map.npz to start from, checked when the job
    was submitted), live_viewer (None, or {"host": ...} to run a SLAM job with a live browser
    viewer: `on_viewer(url, None)` when it starts, `on_viewer(None, "closed")` before it is
    closed, `on_viewer(None, reason)` when it could not start).
    """
    from server.options import pipeline_config
    from server.uploads import relative_message
    from vslam.io import SequenceError, open_sequence, write_euroc
    from vslam.map.reuse import load_slam_map
    from vslam.mapio import MapFormatError
    from vslam.outputs import write_outputs
    from vslam.pipeline import Pipeline
    from vslam.pipeline.backend_process import BackendProcessError
    from vslam.pipeline.records import RunRecorder

    seq_dir = Path(task["sequence"])
    extract_root = Path(task["extract_root"])
    work = Path(task["work_dir"])
    results = Path(task["results_dir"])
    options = task["options"]
    counts = {"keyframes": 0, "landmarks": 0, "lost": 0, "loops": 0, "relocalized": 0}
    tracks: set[int] = set()  # ids of the moving objects seen so far
    notify = on_viewer or _no_viewer
    viewer = None
    shown = False  # the live viewer was given the final result
    try:
        seq = open_sequence(seq_dir, max_frames=options.get("max_frames"))
        config = pipeline_config(options, task["preset"])
        start_record = None
        if task.get("start_map"):
            start = load_slam_map(task["start_map"], seq.camera)
            # What the map held before this run grows it.
            start_record = {**start.record(), "path": map_label(options)}
            pipeline = Pipeline(seq.camera, config, start_map=start.slam_map)
        else:
            pipeline = Pipeline(seq.camera, config)
        total = len(seq)
        frames = seq
        if task.get("live_viewer"):
            # It never slows the run: its on_event only appends under a lock, and its
            # publisher thread pushes the latest state a few times a second (drops the rest).
            viewer, frames = _start_live_viewer(
                pipeline, seq, task["live_viewer"], f"vslam job: {task['name']}", notify
            )
        last = {"fps": 0.0}
        gone: list[bool] = []

        def on_event(event: object) -> None:
            if gone:
                return
            payload = event_payload(event)
            if payload is None:
                return
            kind = payload["type"]
            if kind == "pose":
                last["fps"] = payload["fps"]
            elif kind == "keyframe":
                counts["keyframes"] += 1
                counts["landmarks"] += payload["new_landmarks"]
            elif kind == "lost":
                counts["lost"] += 1
            elif kind == "loop_closed":
                counts["loops"] += 1
            elif kind == "relocalized":
                counts["relocalized"] += 1
            elif kind == "moving_objects":
                tracks.update(int(o["id"]) for o in payload["objects"])
            try:
                send(payload)
            except ParentGone:  # the event bus would swallow it; should_stop ends the run
                gone.append(True)

        frames_done = [0]

        def on_frame(done: int, _total: int) -> None:
            frames_done[0] = done
            send(
                {
                    "type": "progress",
                    "frames_done": done,
                    "frames_total": total,
                    "fps": round(last["fps"], 3),
                    "keyframes": counts["keyframes"],
                    "landmarks": counts["landmarks"],
                    "lost_frames": counts["lost"],
                    "loops": counts["loops"],
                    "relocalized": counts["relocalized"],
                    "moving_objects": len(tracks),
                }
            )

        recorder = RunRecorder()
        pipeline.subscribe(recorder)
        pipeline.subscribe(on_event)
        result = pipeline.run(
            frames, should_stop=lambda: bool(gone) or should_stop(), on_frame=on_frame
        )
        if gone:
            raise ParentGone
        # The back end's last corrections (loops, keyframes) can come after the last frame.
        on_frame(frames_done[0], total)
        if viewer is not None and result.complete:
            shown = _show_result(viewer, result)
        fields = {
            "frames_done": len(result.timestamps) + len(result.uninitialized_frames),
            "frames_total": total,
            "fps": round(float(result.fps), 3),
            "keyframes": len(result.keyframe_indices),
            "landmarks": len(result.landmark_ids),
            "lost_frames": len(result.lost_frames),
        }
        if not result.complete:
            return "canceled", None, fields
        work.mkdir(parents=True, exist_ok=True)
        extra = {
            "job_id": task["job_id"],
            "sequence": task["name"],
            "layout": task["layout"],
            "preset": task["preset"],
            "backend": bool(options.get("backend", True)),
            "start_map": start_record,
            "localize_only": bool(options.get("localize_only", False)),
        }
        summary = write_outputs(
            result,
            work,
            groundtruth=seq.groundtruth,
            extra=extra,
            config=config,
            records=recorder,
            frame_ms=pipeline.realtime.latency_ms,
        )
        write_euroc(work / EUROC_FILE, result.world_from_cam, result.timestamps)
        publish_results(work, results)
        fields["summary"] = summary
        return "succeeded", None, fields
    except SequenceError as exc:
        return "failed", relative_message(str(exc), extract_root), {}
    except MapFormatError as exc:  # checked at submission; only a damaged job folder gets here
        return "failed", str(exc).replace(str(task["start_map"]), map_label(options)), {}
    except BackendProcessError as exc:  # the back end kept dying or raised: the real reason
        log.error("job %s: %s", task["job_id"], exc)
        return "failed", f"the back end failed: {exc}", {}
    finally:
        if viewer is not None:  # the worker runs other jobs next: never leave it open
            _close_live_viewer(viewer, shown, notify)
        shutil.rmtree(work, ignore_errors=True)
