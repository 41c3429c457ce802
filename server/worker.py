"""Code that runs inside the worker processes (never in the API process).

Two entry points, both started with the multiprocessing *spawn* context and talking to the
server over a `multiprocessing.Pipe`:

`job_worker_main`
    A long-lived job worker. Messages from the server: `("run", task)`,
    `("cancel", job_id, attempt)` and `("stop",)`.
    Messages to the server: `("ready", pid)`, `("event", job_id, attempt, event)` (progress,
    pose, keyframe and map events), `("viewer", job_id, attempt, url, note)` (the URL of a
    SLAM job's live viewer when it starts; `url` None with `note` "closed" when the viewer is
    closed at the end of the job, or with the reason it could not start) and
    `("finished", job_id, attempt, state, error, fields)`.
    The whole job (reading, pipeline with its GTSAM objects, writing results) happens here;
    so does a SLAM job's live browser viewer (`vslam.viewer.live_viewer`, when the task has
    `live_viewer`; closed when the job ends, however it ends, since the worker is reused) and
    an SfM job (`run_sfm_job`: pycolmap holds the GIL while it matches features, which
    must never stall the API process).
    Results are written into a private folder, zipped, and the folder renamed into place, so
    the server never serves a partial file. Between frames the worker polls its pipe for a
    cancel (or stop) request; it stops everything when its parent process disappears (a
    killed server must not leave orphans finishing jobs that were already written off).

`session_worker_main`
    One live session: a `Pipeline` fed frame by frame. Request/reply: `("frame", seq, t,
    left_bytes, right_bytes)` -> `("frame", reply)`, `("snapshot", what)` -> `("snapshot",
    payload)`, `("stop",)`.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import tempfile
import time
import traceback
import zipfile
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("server.worker")

#: Written next to what `vslam.outputs.write_outputs` writes (`OUTPUT_FILES`).
EUROC_FILE = "trajectory_euroc.csv"
RESULTS_ZIP = "results.zip"


class _ParentGone(Exception):
    """The server process is gone (pipe broken or re-parented)."""


def _init_process(log_level: str) -> None:
    # Ctrl-C in a terminal goes to the whole process group: the server handles it and stops us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(
        level=getattr(logging, log_level.upper(), logging.INFO),
        format="%(levelname)s %(name)s[%(process)d]: %(message)s",
    )


def pose_payload(world_from_cam: np.ndarray, timestamp: float) -> dict[str, Any]:
    """A pose as a 4x4 nested list (world_from_cam) and as a TUM row."""
    from vslam.geometry import quat_xyzw_from_matrix

    T = np.asarray(world_from_cam, dtype=np.float64)
    q = quat_xyzw_from_matrix(T[:3, :3])
    t = T[:3, 3]
    return {
        "world_from_cam": T.tolist(),
        "tum": [float(timestamp), *map(float, t), *map(float, q)],
    }


def event_payload(event: object) -> dict[str, Any] | None:
    """JSON-ready dict of a pipeline event (None for events not forwarded)."""
    from vslam.pipeline import FrameTracked, KeyframeAdded, MapUpdated, TrackingLost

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
            "keyframes": {
                str(k): np.asarray(v).tolist() for k, v in sorted(event.keyframe_poses.items())
            },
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
    return None


# ---------------------------------------------------------------------------- jobs
def _zip_results(folder: Path) -> None:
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
    except _ParentGone:
        pass  # the job loop notices it too
    finally:
        try:
            viewer.close()
        except Exception:
            log.warning("live viewer: close failed:\n%s", traceback.format_exc())


def _no_viewer(url: str | None, note: str | None) -> None:
    pass


def run_job(
    task: dict[str, Any], send: Any, should_stop: Any, on_viewer: ViewerNotice | None = None
) -> tuple[str, str | None, dict]:
    """Run one job; returns (state, error, fields). `send(event_dict)` forwards events.

    task keys: job_id, attempt, mode, sequence (folder), extract_root (where the zip was
    extracted), work_dir, results_dir, options (JobOptions dict), preset, layout, name,
    frames_total, live_viewer (None, or {"host": ...} to run a SLAM job with a live browser
    viewer: `on_viewer(url, None)` when it starts, `on_viewer(None, "closed")` before it is
    closed, `on_viewer(None, reason)` when it could not start). SfM jobs (mode "sfm") go to
    `run_sfm_job`.
    """
    if task.get("mode") == "sfm":
        return run_sfm_job(task, send, should_stop)
    from server.options import pipeline_config
    from server.uploads import relative_message
    from vslam.io import SequenceError, open_sequence, write_euroc
    from vslam.outputs import write_outputs
    from vslam.pipeline import Pipeline

    seq_dir = Path(task["sequence"])
    extract_root = Path(task["extract_root"])
    job_root = Path(task["results_dir"]).parent
    work = Path(task["work_dir"])
    results = Path(task["results_dir"])
    options = task["options"]
    counts = {"keyframes": 0, "landmarks": 0, "lost": 0}
    notify = on_viewer or _no_viewer
    viewer = None
    shown = False  # the live viewer was given the final result
    try:
        seq = open_sequence(seq_dir, max_frames=options.get("max_frames"))
        config = pipeline_config(options, task["preset"])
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
            try:
                send(payload)
            except _ParentGone:  # the event bus would swallow it; should_stop ends the run
                gone.append(True)

        def on_frame(done: int, _total: int) -> None:
            send(
                {
                    "type": "progress",
                    "frames_done": done,
                    "frames_total": total,
                    "fps": round(last["fps"], 3),
                    "keyframes": counts["keyframes"],
                    "landmarks": counts["landmarks"],
                    "lost_frames": counts["lost"],
                }
            )

        pipeline.subscribe(on_event)
        result = pipeline.run(
            frames, should_stop=lambda: bool(gone) or should_stop(), on_frame=on_frame
        )
        if gone:
            raise _ParentGone
        if viewer is not None and result.complete:
            shown = _show_result(viewer, result)
        fields = {
            "frames_done": len(result.timestamps),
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
        }
        summary = write_outputs(
            result, work, groundtruth=seq.groundtruth, extra=extra, config=config
        )
        write_euroc(work / EUROC_FILE, result.world_from_cam, result.timestamps)
        _publish_results(work, results)
        fields["summary"] = summary
        return "succeeded", None, fields
    except SequenceError as exc:
        return "failed", relative_message(str(exc), extract_root), {}
    except _ParentGone:
        raise
    except Exception as exc:
        return _internal_failure(task["job_id"], exc, job_root)
    finally:
        if viewer is not None:  # the worker runs other jobs next: never leave it open
            _close_live_viewer(viewer, shown, notify)
        shutil.rmtree(work, ignore_errors=True)


def _internal_failure(job_id: str, exc: Exception, job_root: Path) -> tuple[str, str, dict]:
    """The (state, error, fields) of a job that hit an unexpected error (logged with its trace;
    paths in the message are made relative to the job folder)."""
    from server.uploads import relative_message

    log.error("job %s failed:\n%s", job_id, traceback.format_exc())
    message = relative_message(f"{type(exc).__name__}: {exc}", job_root)
    return "failed", f"internal error: {message}", {}


def _publish_results(work: Path, results: Path) -> None:
    """Zip `work` and rename it to `results` (which then appears complete, in one step)."""
    _zip_results(work)
    if results.exists():
        shutil.rmtree(results)
    os.replace(work, results)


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
    """Run one SfM job (`vslam.sfm.run_sfm` on the uploaded images); like `run_job`.

    Outcomes: every image registered -> "succeeded". Some or none registered (run_sfm's status
    "incomplete" / "failed") -> "failed" with a message saying how many registered, and
    `partial_results=True`: the results folder (partial model, summary.json with
    `complete: false`) is still published, so it can be downloaded and inspected, but the job
    never counts as succeeded. A stop request -> "canceled" (nothing published).
    """
    import json
    import threading

    from server.options import sfm_options
    from server.uploads import relative_message
    from vslam.io import read_tum, write_euroc
    from vslam.outputs import atomic_write
    from vslam.sfm import SfmError, run_sfm

    images = Path(task["sequence"])
    extract_root = Path(task["extract_root"])
    job_root = Path(task["results_dir"]).parent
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
            except _ParentGone:  # run_sfm would swallow it; stop() ends the run
                gone.append(True)

    def stop() -> bool:
        if gone:
            return True
        with lock:
            try:
                return bool(should_stop())
            except _ParentGone:
                gone.append(True)
                return True

    try:
        summary = run_sfm(
            images, work, progress=on_progress, should_stop=stop, **sfm_options(task["options"])
        )
        if gone:
            raise _ParentGone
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
        _publish_results(work, results)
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
    except _ParentGone:
        raise
    except Exception as exc:
        return _internal_failure(task["job_id"], exc, job_root)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def job_worker_main(
    slot: int,
    conn: Connection,
    log_level: str = "info",
    max_jobs: int = 50,
    live_viewer: bool = False,
) -> None:
    """Entry point of a job worker process (see the module docstring).

    The worker exits (and the server spawns a fresh one) after `max_jobs` jobs, which bounds
    any memory a long series of jobs could accumulate. `live_viewer`: jobs may come with a live
    viewer (its modules are imported up front).
    """
    _init_process(log_level)
    parent = os.getppid()
    # Warm up: import everything a job needs before saying we are ready.
    import server.options  # noqa: F401
    import vslam.outputs  # noqa: F401
    import vslam.pipeline  # noqa: F401

    if live_viewer:
        try:
            import vslam.viewer  # noqa: F401
        except Exception:  # reported per job (the job runs without a viewer)
            log.warning("worker %d: the viewer cannot be imported", slot, exc_info=True)

    def send(message: tuple) -> None:
        if os.getppid() != parent:
            raise _ParentGone
        try:
            conn.send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            raise _ParentGone from None

    done = 0
    try:
        send(("ready", os.getpid()))
        while done < max_jobs:
            try:
                if not conn.poll(1.0):
                    if os.getppid() != parent:
                        return
                    continue
                message = conn.recv()
            except (EOFError, OSError):
                return
            if message[0] == "stop":
                return
            if message[0] != "run":
                continue
            task = message[1]
            job_id, attempt = task["job_id"], task["attempt"]
            log.info("worker %d: job %s (attempt %d) starts", slot, job_id, attempt)
            t0 = time.perf_counter()

            flags = {"cancel": False, "stop": False}

            def should_stop(job_id: str = job_id, flags: dict = flags) -> bool:
                try:
                    while conn.poll():
                        request = conn.recv()
                        if request[0] == "cancel" and request[1] == job_id:
                            flags["cancel"] = True
                        elif request[0] == "stop":
                            flags["cancel"] = flags["stop"] = True
                except (EOFError, OSError):
                    raise _ParentGone from None
                return flags["cancel"] or os.getppid() != parent

            state, error, fields = run_job(
                task,
                lambda ev, j=job_id, a=attempt: send(("event", j, a, ev)),
                should_stop,
                lambda url, note, j=job_id, a=attempt: send(("viewer", j, a, url, note)),
            )
            if os.getppid() != parent:
                return
            log.info(
                "worker %d: job %s %s in %.2f s", slot, job_id, state, time.perf_counter() - t0
            )
            send(("finished", job_id, attempt, state, error, fields))
            done += 1
            if flags["stop"]:
                return
    except _ParentGone:
        log.warning("worker %d: the server is gone; exiting", slot)
    finally:
        try:
            conn.close()
        except OSError:
            pass


# ---------------------------------------------------------------------------- sessions
def _decode(data: bytes, what: str) -> np.ndarray:
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
    except cv2.error as exc:  # e.g. over OPENCV_IO_MAX_IMAGE_PIXELS
        raise ValueError(f"{what} image cannot be decoded ({str(exc).strip()[-120:]})") from None
    if img is None or img.size == 0:
        raise ValueError(f"{what} image is not a decodable PNG or JPEG")
    return img


def _snapshot(pipeline: Any, what: str, processed: int) -> bytes:
    from vslam.io import write_euroc, write_kitti, write_ply, write_tum

    with tempfile.TemporaryDirectory(prefix="vslam-session-") as tmp:
        path = Path(tmp) / "out"
        if processed == 0:
            poses = np.zeros((0, 4, 4))
            stamps = np.zeros(0)
            points = np.zeros((0, 3))
            grey = np.zeros(0, dtype=np.uint8)
        else:
            result = pipeline.finish(complete=False)
            poses, stamps = result.world_from_cam, result.timestamps
            finite = np.isfinite(result.landmarks).all(axis=1)
            points, grey = result.landmarks[finite], result.landmark_colors[finite]
        if what == "tum":
            write_tum(path, poses, stamps)
        elif what == "kitti":
            write_kitti(path, poses)
        elif what == "euroc":
            write_euroc(path, poses, stamps)
        elif what == "map":
            colors = np.repeat(grey[:, None], 3, axis=1).astype(np.uint8)
            write_ply(path, points, colors)
        else:
            raise ValueError(f"unknown snapshot {what!r}")
        return path.read_bytes()


def session_worker_main(
    conn: Connection, calibration: dict[str, Any], options: dict[str, Any], log_level: str = "info"
) -> None:
    """Entry point of a live-session process (see the module docstring)."""
    _init_process(log_level)
    parent = os.getppid()
    try:
        from server.options import Calibration, pipeline_config
        from vslam.frames import StereoFrame
        from vslam.pipeline import Pipeline

        camera = Calibration(**calibration).camera()
        pipeline = Pipeline(camera, pipeline_config(options, options.get("preset") or "default"))
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    events: list[dict[str, Any]] = []
    pipeline.subscribe(lambda ev: events.append(event_payload(ev) or {}))
    conn.send(("ready", os.getpid()))
    processed = 0
    keyframes = 0
    landmarks = 0
    last_t: float | None = None
    while True:
        try:
            if not conn.poll(1.0):
                if os.getppid() != parent:
                    return
                continue
            message = conn.recv()
        except (EOFError, OSError):
            return
        kind = message[0]
        if kind == "stop":
            return
        try:
            if kind == "frame":
                _, seq, timestamp, left_bytes, right_bytes = message
                t0 = time.perf_counter()
                try:
                    left = _decode(left_bytes, "left")
                    right = _decode(right_bytes, "right")
                    if last_t is not None and timestamp <= last_t:
                        raise ValueError(
                            f"timestamp {timestamp} is not after the previous frame's {last_t}"
                        )
                    frame = StereoFrame(
                        index=processed, timestamp=timestamp, left=left, right=right
                    )
                    t_decoded = time.perf_counter()
                    events.clear()
                    pipeline.process(frame)
                except ValueError as exc:
                    error = {"type": "error", "frame": seq, "error": str(exc)}
                    conn.send(("frame", {"reply": error, "events": []}))
                    continue
                processed += 1
                last_t = timestamp
                t1 = time.perf_counter()
                pose = next((e for e in events if e.get("type") == "pose"), None)
                extra = [e for e in events if e.get("type") in ("map", "keyframe", "lost")]
                keyframes += sum(1 for e in extra if e["type"] == "keyframe")
                landmarks += sum(e.get("new_landmarks", 0) for e in extra)
                reply = {
                    "type": "pose",
                    "frame": seq,
                    **(pose or {}),
                    "decode_ms": round(1e3 * (t_decoded - t0), 3),
                    "process_ms": round(1e3 * (t1 - t_decoded), 3),
                    "keyframes": keyframes,
                    "landmarks": landmarks,
                }
                conn.send(("frame", {"reply": reply, "events": extra}))
            elif kind == "snapshot":
                conn.send(("snapshot", _snapshot(pipeline, message[1], processed)))
        except (BrokenPipeError, EOFError, OSError):
            return
        except Exception as exc:  # a bug must not kill the session silently
            log.error("session worker: %s", traceback.format_exc())
            error = {"type": "error", "error": f"internal error: {type(exc).__name__}: {exc}"}
            try:
                if kind == "frame":
                    error["frame"] = message[1]
                    conn.send(("frame", {"reply": error, "events": []}))
                else:
                    conn.send(("error", error["error"]))
            except OSError:
                return
