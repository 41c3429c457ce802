"""The job scheduler: N long-lived worker processes and the dispatcher thread that feeds them.

Each worker slot owns one spawn-context process and a duplex pipe (tasks and cancel requests
one way, events and results the other; no shared semaphores, so no resource tracker). The
dispatcher thread waits on every pipe and process sentinel at once
(`multiprocessing.connection.wait`), so it notices a message, a finished job or a dead worker
immediately. It is the only writer of running-job state: it claims queued jobs (FIFO) for idle
slots, records progress (throttled) and results, keeps the URL of a running job's live viewer
(in memory: it lives as long as the job runs), publishes every event to the `EventHub`, kills
a worker whose canceled job does not stop within `cancel_grace_s`, and respawns dead or
recycled workers.

Restart policy (documented in the README): a job that was running when the server stopped --
cleanly or not -- is re-queued, keeping its inputs, until it has had `max_attempts` attempts;
then (or always, when `requeue_interrupted` is off) it is failed with the reason "server
stopped while the job was running" (clean stop) or "server restarted while the job was
running" (found at start-up). Queued jobs stay queued and run after the restart.

Disk: a job keeps its inputs until it has ended for good (succeeded, failed, canceled; at once
for a job canceled while queued), unless `keep_inputs`. A failed or canceled job keeps nothing
(a failed SfM job its partial results), so its folder goes too.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import socket
import sqlite3
import threading
import time
from contextlib import suppress
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

from server import db
from server.db import JobStore
from server.events import EventHub
from server.models import job_out
from server.resources import disk_full_message
from server.settings import Settings
from server.slots import LiveViewer, _Slot, describe_error, exit_description, stop_process
from server.uploads import remove_tree
from server.workers.common import START_MAP

log = logging.getLogger(__name__)

RESTARTED = "server restarted while the job was running"
STOPPED = "server stopped while the job was running"
PROGRESS_WRITE_INTERVAL_S = 0.25
#: Dispatcher steps failing in a row (a bug of ours; about 40 s of retries) before the
#: dispatcher gives up.
MAX_STEP_FAILURES = 10
#: What `JobManager._store` returns when the write failed.
STORE_FAILED = object()


class JobManager:
    """Owns the worker processes; thread-safe `wake`, `cancel`, `abort` for the API."""

    #: Failed dispatcher steps in a row before it stops (None: it never does).
    max_step_failures: int | None = MAX_STEP_FAILURES

    def __init__(self, settings: Settings, store: JobStore, hub: EventHub) -> None:
        self.settings = settings
        self.store = store
        self.hub = hub
        self._ctx = mp.get_context("spawn")
        self._slots = [_Slot(i) for i in range(settings.workers)]
        self._lock = threading.RLock()
        self._stopping = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._thread: threading.Thread | None = None
        #: Why the job store cannot be written now (None: it can).
        self.store_error: str | None = None
        #: Why the dispatcher stopped for good (None: it runs).
        self.broken: str | None = None
        #: Why its last step failed, while steps fail (None: the last one worked).
        self.step_error: str | None = None
        #: Jobs that ended but whose end the store could not record: id -> (attempt, cause).
        self._unrecorded: dict[str, tuple[int, str]] = {}

    # ------------------------------------------------------------------ paths
    def job_dir(self, job_id: str) -> Path:
        return self.settings.jobs_dir / job_id

    def results_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "results"

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._recover()
        for slot in self._slots:
            self._spawn(slot)
        self._start_dispatcher()
        log.info("job manager started with %d worker process(es)", len(self._slots))

    def _recover(self) -> None:
        """At start-up: apply the restart policy to jobs left running, clean up after a crash."""
        recovered = self.store.recover(
            RESTARTED, self.settings.requeue_interrupted, self.settings.max_attempts
        )
        for job_id, state in recovered.items():
            log.warning("job %s was running when the server stopped: now %s", job_id, state)
        self._cleanup_stale()

    def _start_dispatcher(self) -> None:
        self._thread = threading.Thread(target=self._run, name="vslam-dispatcher", daemon=True)
        self._thread.start()

    def _cleanup_stale(self) -> None:
        """Remove what a crash can leave: partial work folders, folders without a job record,
        inputs of finished jobs, results of jobs that did not succeed (except the partial
        results a failed SfM job keeps)."""
        jobs_dir = self.settings.jobs_dir
        if not jobs_dir.is_dir():
            return
        for folder in jobs_dir.iterdir():
            for work in folder.glob(".work-*"):
                remove_tree(work)
            job = self.store.get(folder.name)
            if job is None:
                remove_tree(folder)
            elif job["state"] in db.TERMINAL:
                if job["state"] != db.SUCCEEDED and not job["partial_results"]:
                    remove_tree(folder / "results")  # results of a run that was written off
                self._tidy(folder.name)
        for job_id in self.store.ids(db.QUEUED):
            job = self.store.get(job_id)
            if job and not (self.job_dir(job_id) / (job["sequence_path"] or "-")).is_dir():
                self.store.fail_queued(job_id, "the job's input files are missing")

    def _stop_dispatching(self) -> bool:
        """Stop the dispatcher thread; False when the manager was stopped already."""
        if self._stopping.is_set():
            return False
        self._stopping.set()
        self.wake()
        if self._thread is not None:
            self._thread.join(timeout=10)
        return True

    def stop(self) -> None:
        """Stop dispatching, write off running jobs, stop every worker (idempotent)."""
        if not self._stop_dispatching():
            return
        with self._lock:
            busy = [s.process for s in self._slots if s.job_id is not None and s.process]
            failed = self._interrupt_running()
            for slot in self._slots:
                if slot.conn is not None:
                    try:
                        slot.conn.send(("stop",))
                    except OSError:
                        pass
            procs = [s.process for s in self._slots if s.process is not None]
        for proc in busy:
            if proc.is_alive():
                proc.terminate()
        deadline = time.monotonic() + 5
        for proc in procs:
            stop_process(proc, max(0.1, deadline - time.monotonic()), 2)
        for slot in self._slots:
            if slot.conn is not None:
                slot.conn.close()
                slot.conn = None
        for job_id in failed:  # its worker is gone now
            self._tidy(job_id)
        self._wake_r.close()
        self._wake_w.close()
        log.info("job manager stopped")

    def wake(self) -> None:
        """Make the dispatcher look at the queue now (after a submission)."""
        try:
            self._wake_w.send(b"x")
        except (BlockingIOError, OSError):
            pass

    def _interrupt_running(self) -> list[str]:
        """At a stop: write off every running job (re-queued or failed, by the restart policy);
        returns the ids of those failed. The caller holds the lock."""
        failed = []
        for slot in self._slots:
            if slot.job_id is None:
                continue
            state = self._store(
                self.store.interrupt,
                slot.job_id,
                slot.attempt,
                STOPPED,
                self.settings.requeue_interrupted,
                self.settings.max_attempts,
            )  # a store that cannot be written: the job is written off at the next start
            log.warning("job %s interrupted by shutdown: now %s", slot.job_id, state)
            if state == db.FAILED:
                failed.append(slot.job_id)
            slot.job_id = None
        return failed

    # ------------------------------------------------------------------ API commands
    def workers_alive(self) -> int:
        with self._lock:
            return sum(1 for s in self._slots if s.process is not None and s.process.is_alive())

    def cancel(self, job_id: str) -> str:
        """Cancel a job: 'canceled' (it was queued), 'requested' (running), or 'not_active'."""
        with self._lock:
            if self.store.cancel_queued(job_id):
                self._tidy(job_id)  # no worker has it: its inputs go at once
                self._publish_state(job_id)
                return "canceled"
            slot = self._slot_of(job_id)
            if slot is None:
                return "not_active"
            if slot.cancel_deadline is None:
                self._request_cancel(slot)
                slot.cancel_deadline = time.monotonic() + self.settings.cancel_grace_s
            self.store.request_cancel(job_id)
        self._publish_state(job_id)
        self.wake()
        return "requested"

    def _request_cancel(self, slot: _Slot) -> None:
        """Ask the worker running `slot`'s job to stop it (between frames)."""
        if slot.conn is not None:
            try:
                slot.conn.send(("cancel", slot.job_id, slot.attempt))
            except OSError:
                pass  # the worker is dying; _on_death settles the job

    def abort(self, job_id: str) -> None:
        """Stop a job at once, whatever its state (before deleting it): kill its worker."""
        with self._lock:
            self.store.cancel_queued(job_id)
            slot = self._slot_of(job_id)
            if slot is None:
                return
            slot.aborting = True
            proc = slot.process
            proc.terminate()
        proc.join(timeout=5)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
        self.wake()

    def live_viewer(self, job_id: str) -> LiveViewer | None:
        """The live viewer of a job running now (None: the job is not running on a worker)."""
        with self._lock:
            slot = self._slot_of(job_id)
            return None if slot is None else slot.viewer

    def placement(self, job_id: str) -> dict[str, Any] | None:
        """The `placement` event of a running job (where it runs), when its executor sends one."""
        return None

    def _slot_of(self, job_id: str) -> _Slot | None:
        return next((s for s in self._slots if s.job_id == job_id), None)

    # ------------------------------------------------------------------ workers
    def _spawn(self, slot: _Slot) -> None:
        from server.workers.job_process import job_worker_main

        parent_end, child_end = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=job_worker_main,
            args=(
                slot.index,
                child_end,
                self.settings.log_level,
                self.settings.max_jobs_per_worker,
                self.settings.live_viewer,
            ),
            name=f"vslam-job-worker-{slot.index}",
            daemon=True,
        )
        proc.start()
        child_end.close()
        slot.process, slot.conn, slot.ready, slot.pid = proc, parent_end, False, proc.pid
        slot.job_id, slot.cancel_deadline, slot.aborting = None, None, False
        slot.viewer, slot.failure = None, None
        log.debug("spawned job worker %d (pid %d)", slot.index, proc.pid)

    def _on_death(self, slot: _Slot) -> None:
        proc = slot.process
        proc.join(timeout=1)
        code = proc.exitcode
        if slot.job_id is not None and not slot.aborting:
            if slot.failure is not None:
                state, error = db.FAILED, slot.failure
            elif slot.cancel_deadline is not None:
                state, error = db.CANCELED, None
            else:
                state, error = db.FAILED, f"the worker process died ({exit_description(code)})"
            self._finish(slot.job_id, slot.attempt, state, error)
            log.error(
                "job worker %d (pid %s) exited (%s) during job %s",
                slot.index,
                slot.pid,
                exit_description(code),
                slot.job_id,
            )
        elif not slot.ready and not slot.aborting:
            slot.failures += 1
            log.error("job worker %d exited with %s before it was ready", slot.index, code)
        if slot.conn is not None:
            slot.conn.close()
        slot.process, slot.conn, slot.job_id, slot.ready = None, None, None, False
        slot.viewer, slot.failure = None, None
        if slot.failures >= 3:
            slot.respawn_at = time.monotonic() + min(60.0, 2.0**slot.failures)
        else:
            slot.respawn_at = 0.0

    # ------------------------------------------------------------------ dispatcher
    def _run(self) -> None:
        """The dispatcher loop. A store write that fails (disk full, I/O error) is handled
        where it happens (`_store`), and a failure on one job ends that job (`_step`); any other
        exception is a bug of ours: it is logged with its trace, shown by /healthz, and retried
        with a growing pause, and after `max_step_failures` failures in a row the dispatcher
        stops, failing the running jobs with the reason, instead of looping on it forever."""
        failures = 0
        while not self._stopping.is_set():
            try:
                self._step()
                failures, self.step_error = 0, None
            except Exception as exc:
                failures += 1
                self.step_error = describe_error(exc)
                log.exception("dispatcher step failed (%d in a row)", failures)
                limit = self.max_step_failures
                if limit is not None and failures >= limit:
                    self._give_up(f"internal error in the job dispatcher: {self.step_error}")
                    return
                self._stopping.wait(min(5.0, 0.25 * 2**failures))

    def _give_up(self, reason: str) -> None:
        """Stop dispatching for good: fail every running job with `reason`, stop the workers."""
        log.critical("the job dispatcher stopped: %s", reason)
        with self._lock:
            self.broken = reason
            for slot in self._slots:
                if slot.job_id is not None:
                    self._finish(slot.job_id, slot.attempt, db.FAILED, reason)
                    slot.job_id = None
                if slot.process is not None and slot.process.is_alive():
                    slot.process.kill()

    # ------------------------------------------------------------------ store writes
    def _store(self, write: Any, *args: Any, **kwargs: Any) -> Any:
        """`write(*args, **kwargs)` on the job store; `STORE_FAILED` when SQLite cannot write
        (disk full, I/O error, locked for longer than its time-out): logged once per outage,
        not per attempt. The caller decides what the failure means for its job."""
        try:
            result = write(*args, **kwargs)
        except sqlite3.Error as exc:
            what = "disk full: " if disk_full_message(exc) else ""
            cause = f"{what}the job store cannot be written ({exc})"
            if self.store_error != cause:
                log.error("%s; jobs whose state cannot be recorded will fail", cause)
            self.store_error = cause
            return STORE_FAILED
        if self.store_error is not None:
            log.warning("the job store can be written again")
            self.store_error = None
        return result

    def _end_with(self, slot: _Slot, cause: str) -> None:
        """Fail `slot`'s running job with `cause` (a store write failed, the dispatcher failed
        on it): its worker is told to stop it (and killed after `cancel_grace_s`); whatever
        the worker then reports, the job is recorded as failed with `cause`."""
        if slot.job_id is None or slot.failure is not None:
            return
        log.error("job %s fails: %s", slot.job_id, cause)
        slot.failure = cause
        if slot.cancel_deadline is None:
            self._request_cancel(slot)
            slot.cancel_deadline = time.monotonic() + self.settings.cancel_grace_s

    def _finish(
        self,
        job_id: str,
        attempt: int,
        state: str,
        error: str | None,
        fields: dict[str, Any] | None = None,
    ) -> None:
        """Record a job's end; when the store cannot be written, the job is failed with that
        cause as soon as it can (`_retry_unrecorded`, every dispatcher step)."""
        fields = dict(fields or {})
        summary = fields.pop("summary", None)
        done = self._store(
            self.store.finish, job_id, attempt, state, error=error, summary=summary, **fields
        )
        if done is STORE_FAILED:
            self._unrecorded[job_id] = (attempt, self.store_error or "the job store failed")
        elif done:
            self._after_finish(job_id)

    def _retry_unrecorded(self) -> None:
        """Fail the jobs whose end could not be recorded, with the store's failure as the
        reason (their results, written or not, are removed: the record of the run is lost)."""
        for job_id, (attempt, cause) in list(self._unrecorded.items()):
            done = self._store(self.store.finish, job_id, attempt, db.FAILED, error=cause)
            if done is STORE_FAILED:
                return
            del self._unrecorded[job_id]
            remove_tree(self.results_dir(job_id))
            if done:
                self._after_finish(job_id)

    def _step(self) -> None:
        with self._lock:
            waitables: list[Any] = [self._wake_r]
            for slot in self._slots:
                if slot.conn is not None:
                    waitables.append(slot.conn)
                if slot.process is not None:
                    waitables.append(slot.process.sentinel)
        ready = wait(waitables, timeout=0.5)
        if self._wake_r in ready:
            self._drain_wake()
        if self._stopping.is_set():
            return
        with self._lock:
            self._retry_unrecorded()
            for slot in self._slots:
                try:
                    self._step_slot(slot)
                except Exception as exc:  # a bug of ours: end the slot's job with it, go on
                    log.exception("dispatcher failed on worker %d", slot.index)
                    self._fail_slot(
                        slot, f"internal error in the job dispatcher: {describe_error(exc)}"
                    )
            self._dispatch()

    def _step_slot(self, slot: _Slot) -> None:
        now = time.monotonic()
        if slot.conn is not None:
            self._drain(slot)
        if slot.process is not None and not slot.process.is_alive():
            self._on_death(slot)
        if slot.process is None and now >= slot.respawn_at:
            self._spawn(slot)
        if (
            slot.job_id is not None
            and slot.cancel_deadline is not None
            and now > slot.cancel_deadline
            and slot.process is not None
        ):
            log.warning(
                "job %s did not stop within %.0f s: killing worker %d",
                slot.job_id,
                self.settings.cancel_grace_s,
                slot.index,
            )
            slot.process.kill()
        self._flush_progress(slot)

    def _fail_slot(self, slot: _Slot, reason: str) -> None:
        """After the dispatcher failed on `slot`: fail its job with `reason` and replace its
        worker (whose state the dispatcher no longer knows)."""
        job_id, attempt = slot.job_id, slot.attempt
        slot.job_id = None
        if slot.process is not None and slot.process.is_alive():
            slot.aborting = True
            slot.process.kill()
        if job_id is not None:
            self._finish(job_id, attempt, db.FAILED, reason)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def _drain(self, slot: _Slot) -> None:
        assert slot.conn is not None
        try:
            while slot.conn.poll():
                self._handle(slot, slot.conn.recv())
        except (EOFError, OSError):
            # The worker is gone; its sentinel fires and _on_death cleans up.
            pass

    def _handle(self, slot: _Slot, message: tuple) -> None:
        kind = message[0]
        if kind == "ready":
            slot.ready, slot.failures = True, 0
            log.debug("job worker %d ready (pid %d)", slot.index, message[1])
            return
        job_id, attempt = message[1], message[2]
        if job_id != slot.job_id or attempt != slot.attempt:
            return  # stale (the job was written off)
        if kind == "event":
            event = message[3]
            if event.get("type") == "progress":
                slot.pending = event
                self._flush_progress(slot)
            self.hub.publish(job_id, event)
        elif kind == "viewer":
            _, _, _, url, note = message
            if url:
                slot.viewer = LiveViewer("live", url=url)
                log.info("job %s: live viewer at %s", job_id, url)
            elif note == "closed":
                slot.viewer = LiveViewer("closed")
            else:
                slot.viewer = LiveViewer("unavailable", note=note)
                log.warning("job %s: no live viewer (%s)", job_id, note)
        elif kind == "finished":
            _, _, _, state, error, fields = message
            if slot.failure is not None:  # the job was failed while it ran
                state, error, fields = db.FAILED, slot.failure, {}
            slot.job_id, slot.cancel_deadline, slot.pending = None, None, {}
            slot.viewer, slot.failure = None, None
            self._finish(job_id, attempt, state, error, fields)

    def _flush_progress(self, slot: _Slot, force: bool = False) -> None:
        if not slot.pending or slot.job_id is None:
            return
        now = time.monotonic()
        if not force and now - slot.last_write < PROGRESS_WRITE_INTERVAL_S:
            return
        fields = {k: v for k, v in slot.pending.items() if k != "type"}
        slot.last_write, slot.pending = now, {}
        if slot.failure is not None:
            return
        done = self._store(self.store.update_progress, slot.job_id, slot.attempt, **fields)
        if done is STORE_FAILED:
            self._end_with(slot, self.store_error or "the job store cannot be written")

    def _after_finish(self, job_id: str) -> None:
        self._tidy(job_id)
        self._publish_state(job_id)

    def _tidy(self, job_id: str) -> None:
        """Remove what a job that has ended for good no longer needs: its inputs (unless
        `keep_inputs`), work folders a killed worker left, and its folder when nothing else is
        in it (a failed or canceled job without partial results)."""
        folder = self.job_dir(job_id)
        if not self.settings.keep_inputs:
            remove_tree(folder / "sequence")
            (folder / START_MAP).unlink(missing_ok=True)
        for work in folder.glob(".work-*"):
            remove_tree(work)
        with suppress(OSError):
            folder.rmdir()  # only when empty

    def _publish_state(self, job_id: str) -> None:
        job = self.store.get(job_id)
        if job is not None:
            self.hub.publish(job_id, {"type": "state", "job": job_out(job)})

    def _task_for(self, job: dict[str, Any]) -> dict[str, Any]:
        """What a worker needs to run `job` (see `server.workers.slam_job.run_slam_job`)."""
        job_dir = self.job_dir(job["id"])
        return {
            "job_id": job["id"],
            "attempt": job["attempt"],
            "mode": job["mode"],
            "frames_total": job["frames_total"],
            "sequence": str(job_dir / job["sequence_path"]),
            "extract_root": str(job_dir / "sequence"),
            "work_dir": str(job_dir / f".work-{job['attempt']}"),
            "results_dir": str(self.results_dir(job["id"])),
            "options": job["options"],
            "preset": job["preset"],
            "layout": job["layout"],
            "name": job["name"],
            "start_map": (str(job_dir / START_MAP) if (job_dir / START_MAP).is_file() else None),
            "live_viewer": (
                {"host": self.settings.viewer_host}
                if self.settings.live_viewer and job["mode"] == "slam"
                else None
            ),
        }

    def _dispatch(self) -> None:
        for slot in self._slots:
            if not (slot.ready and slot.job_id is None and slot.conn is not None):
                continue
            if self._stopping.is_set():
                return
            job = self._store(self.store.claim_next)
            if job is None or job is STORE_FAILED:
                return
            try:
                task = self._task_for(job)
            except Exception as exc:  # a bug of ours, or a record it cannot read: this job's
                log.exception("cannot dispatch job %s", job["id"])
                why = f"internal error in the job dispatcher: {describe_error(exc)}"
                self._finish(job["id"], job["attempt"], db.FAILED, why)
                continue
            try:
                slot.conn.send(("run", task))
            except OSError:
                self._store(self.store.requeue, job["id"], job["attempt"])
                continue
            slot.job_id, slot.attempt, slot.cancel_deadline = job["id"], job["attempt"], None
            slot.last_write, slot.pending = 0.0, {}
            slot.viewer = LiveViewer("starting") if task["live_viewer"] else None
            log.info("job %s -> worker %d (attempt %d)", job["id"], slot.index, job["attempt"])
            self._publish_state(job["id"])
