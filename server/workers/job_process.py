"""The job worker process: a long-lived loop that runs jobs one at a time (SLAM or SfM) and
reports their events and outcome to the server (see `server.workers`)."""

from __future__ import annotations

import logging
import os
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from server.workers.common import ParentGone, init_process, internal_failure, next_message
from server.workers.sfm_job import run_sfm_job
from server.workers.slam_job import ViewerNotice, run_slam_job

log = logging.getLogger(__name__)


def run_job(
    task: dict[str, Any], send: Any, should_stop: Any, on_viewer: ViewerNotice | None = None
) -> tuple[str, str | None, dict]:
    """Run one job of either mode; returns (state, error, fields) (see `run_slam_job`).
    An unexpected error fails the job with its message (logged with its trace)."""
    try:
        if task.get("mode") == "sfm":
            return run_sfm_job(task, send, should_stop)
        return run_slam_job(task, send, should_stop, on_viewer)
    except ParentGone:
        raise
    except Exception as exc:
        return internal_failure(task["job_id"], exc, Path(task["results_dir"]).parent)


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
    init_process(log_level)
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
            raise ParentGone
        try:
            conn.send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            raise ParentGone from None

    done = 0
    try:
        send(("ready", os.getpid()))
        while done < max_jobs:
            message = next_message(conn, parent)
            if message is None or message[0] == "stop":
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
                    raise ParentGone from None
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
    except ParentGone:
        log.warning("worker %d: the server is gone; exiting", slot)
    finally:
        try:
            conn.close()
        except OSError:
            pass
