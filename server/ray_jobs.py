"""The job scheduler on a Ray cluster (`VSLAM_EXECUTOR=ray`): every job is a Ray task.

The API node keeps everything it keeps with local workers (SQLite records, uploads, results,
the restart policy of `server.jobs`); only where a job runs changes. Each slot of the
dispatcher is one task in flight, declaring `ray_num_cpus` and `ray_memory_mb`, on whichever
node Ray picks (`server.workers.ray_task.run_ray_job`):

- Inputs and results go through Ray's object store as bytes (the packed sequence folder and
  start map in; the job's results.zip out), so nodes need no shared folder; the API node
  unpacks results into the job's folder and publishes them in one rename, as locally.
- Events come through an `EventRelay` actor on this node, read by the dispatcher and fanned
  out to the job's WebSocket subscribers as locally.
- Cancel: `ray.cancel` (a KeyboardInterrupt in the task), then `ray.cancel(force=True)`
  (its worker process is killed) once `cancel_grace_s` has passed.
- A task whose worker process or node dies is re-queued, keeping its inputs, until the job
  has had `max_attempts` attempts (the restart policy's bound), then failed with the reason.
- A job still running when the server stops is written off by the restart policy; its task is
  force-canceled (Ray also ends it when this driver goes away).
"""

from __future__ import annotations

import logging
import os
import select
import shutil
import time
from pathlib import Path
from typing import Any

from server import db
from server.db import JobStore
from server.events import EventHub
from server.jobs import JobManager, LiveViewer, _Slot
from server.settings import Settings
from server.workers.common import RESULTS_ZIP

log = logging.getLogger(__name__)

NO_LIVE_VIEWER = "jobs on the Ray executor run without a live viewer (the results' viewer works)"
#: How long the dispatcher waits for the relay or a finished task's outcome.
RAY_CALL_TIMEOUT_S = 60.0
#: How often the slots follow the cluster's CPUs (`ray_max_jobs` 0).
RESIZE_INTERVAL_S = 5.0


class RayJobManager(JobManager):
    """`JobManager` whose slots are Ray tasks instead of local worker processes."""

    #: A failing step here is mostly Ray's (a call to the cluster timing out while a node is
    #: lost): retried with a growing pause, logged and shown by /healthz, never given up on.
    max_step_failures = None

    def __init__(self, settings: Settings, store: JobStore, hub: EventHub) -> None:
        super().__init__(settings, store, hub)
        self._slots = []
        self._ray: Any = None
        self._relay: Any = None
        self._remote: Any = None
        self._resized_at = 0.0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Join the cluster (raises `RayUnavailable` when it cannot), then dispatch."""
        from server.workers.ray_task import EventRelay, run_ray_job
        from vslam.cluster import ray_adapter

        self._ray = ray_adapter.connect(self.settings.ray_address, self.settings.ray_node_ip)
        self._relay = ray_adapter.local_actor(EventRelay)
        self._ray.get(self._relay.drain.remote(), timeout=RAY_CALL_TIMEOUT_S)
        # A fresh worker process per job, as a local worker is recycled: a job canceled by
        # an interrupt must not leave a half-stopped pipeline in the process of the next.
        self._remote = ray_adapter.remote(
            run_ray_job, self.settings.ray_num_cpus, self.settings.ray_memory_mb, True
        )
        cpus = ray_adapter.cluster_cpus()
        self._resize()
        slots = len(self._slots)
        self._recover()
        self._start_dispatcher()
        log.info(
            "job manager started on Ray (%s): %d job(s) at once, %.0f CPU(s) in the cluster",
            self.settings.ray_address,
            slots,
            cpus,
        )

    def stop(self) -> None:
        """Stop dispatching, write off running jobs, force-cancel their tasks (idempotent)."""
        if not self._stop_dispatching():
            return
        with self._lock:
            failed = self._interrupt_running()
            refs = [s.ref for s in self._slots if s.ref is not None]
            for slot in self._slots:
                slot.ref = None
        for ref in refs:
            self._cancel(ref, force=True)
        for job_id in failed:
            self._tidy(job_id)
        from vslam.cluster import ray_adapter

        ray_adapter.shutdown()
        self._wake_r.close()
        self._wake_w.close()
        log.info("job manager stopped")

    def _resize(self) -> None:
        """Slots for `ray_max_jobs` jobs, or (0) for as many as the cluster's CPUs hold now:
        nodes that join (or leave) change it; busy slots are never dropped."""
        from vslam.cluster import ray_adapter

        self._resized_at = time.monotonic()
        want = self.settings.ray_max_jobs
        if not want:
            want = max(1, int(ray_adapter.cluster_cpus() // self.settings.ray_num_cpus))
        with self._lock:
            while len(self._slots) < want:
                self._slots.append(_Slot(len(self._slots), ready=True))
            while len(self._slots) > want and self._slots[-1].job_id is None:
                self._slots.pop()

    def workers_alive(self) -> int:
        """Jobs that can run at once (0 once the cluster is left)."""
        return len(self._slots) if self._ray is not None and self._ray.is_initialized() else 0

    # ------------------------------------------------------------------ API commands
    def _request_cancel(self, slot: _Slot) -> None:
        if slot.ref is not None:
            self._cancel(slot.ref, force=False)

    def placement(self, job_id: str) -> dict[str, Any] | None:
        with self._lock:
            slot = self._slot_of(job_id)
            return None if slot is None else slot.placement

    def abort(self, job_id: str) -> None:
        """Stop a job at once (before deleting it): force-cancel its task; nothing of it is
        recorded afterwards."""
        with self._lock:
            self.store.cancel_queued(job_id)
            slot = self._slot_of(job_id)
            if slot is None or slot.ref is None:
                return
            slot.aborting = True
            self._cancel(slot.ref, force=True)
        self.wake()

    def _cancel(self, ref: Any, force: bool) -> None:
        try:
            self._ray.cancel(ref, force=force)
        except (ValueError, self._ray.exceptions.RayError) as exc:  # it has ended meanwhile
            log.debug("ray.cancel: %s", exc)

    # ------------------------------------------------------------------ dispatcher
    def _step(self) -> None:
        readable, _, _ = select.select([self._wake_r], [], [], 0.1)
        if readable:
            self._drain_wake()
        if self._stopping.is_set():
            return
        if time.monotonic() - self._resized_at > RESIZE_INTERVAL_S:
            self._resize()
        with self._lock:
            refs = {s.ref: s for s in self._slots if s.ref is not None}
        done: list[Any] = []
        if refs:
            done, _ = self._ray.wait(list(refs), num_returns=len(refs), timeout=0)
        # After `wait`: a finished task's last events are in the relay before its outcome.
        messages = self._ray.get(self._relay.drain.remote(), timeout=RAY_CALL_TIMEOUT_S)
        with self._lock:
            for message in messages:
                self._on_message(message)
            for ref in done:
                slot = refs[ref]
                if slot.ref is ref:
                    self._on_task_end(slot)
            now = time.monotonic()
            for slot in self._slots:
                if (
                    slot.ref is not None
                    and slot.cancel_deadline is not None
                    and now > slot.cancel_deadline
                    and not slot.forced
                ):
                    log.warning(
                        "job %s did not stop within %.0f s: force-canceling its Ray task",
                        slot.job_id,
                        self.settings.cancel_grace_s,
                    )
                    self._cancel(slot.ref, force=True)
                    slot.forced = True
                self._flush_progress(slot)
            self._dispatch()

    def _on_message(self, message: tuple) -> None:
        job_id, attempt = message[1], message[2]
        slot = self._slot_of(job_id)
        if slot is None or slot.attempt != attempt:
            return  # stale (the job was written off)
        if message[0] == "placement":
            _, _, _, node_ip, node_id, pid = message
            log.info("job %s runs on Ray node %s %s (pid %d)", job_id, node_ip, node_id, pid)
            slot.pid = int(pid)
            slot.placement = {
                "type": "placement",
                "executor": "ray",
                "node_ip": str(node_ip),
                "node_id": str(node_id),
                "pid": int(pid),
            }
            self.hub.publish(job_id, slot.placement)
            return
        self._handle(slot, message)

    def _on_task_end(self, slot: _Slot) -> None:
        """Record the outcome of `slot`'s finished task and free the slot."""
        from vslam.cluster import ray_adapter

        job_id, attempt = slot.job_id, slot.attempt
        ref, slot.ref = slot.ref, None
        try:
            out = self._ray.get(ref, timeout=RAY_CALL_TIMEOUT_S)
        except Exception as exc:
            failure = ray_adapter.task_failure(exc)
            if failure is None:  # not Ray's: a bug of ours, failed loudly, the slot freed
                log.exception("job %s: reading its Ray task's outcome failed", job_id)
                failure = ray_adapter.TaskFailure("error", f"{type(exc).__name__}: {exc}")
            self._on_task_failure(slot, failure)
            return
        if slot.aborting or job_id is None:
            self._free(slot)
            return
        if out["results"] is not None:
            error = self._publish_results(job_id, attempt, out["results"])
            if error is not None:
                out = {"state": db.FAILED, "error": error, "fields": {}}
        self._handle(slot, ("finished", job_id, attempt, out["state"], out["error"], out["fields"]))
        self._free(slot)

    def _on_task_failure(self, slot: _Slot, failure: Any) -> None:
        job_id, attempt = slot.job_id, slot.attempt
        if slot.aborting or job_id is None:
            self._free(slot)
            return
        if failure.kind == "canceled" or slot.cancel_deadline is not None:
            if self.store.finish(job_id, attempt, db.CANCELED):
                self._after_finish(job_id)
        elif failure.kind == "lost":
            state = self.store.interrupt(
                job_id, attempt, failure.message, True, self.settings.max_attempts
            )
            log.error("job %s (attempt %d): %s; now %s", job_id, attempt, failure.message, state)
            if state == db.FAILED:
                self._after_finish(job_id)
            else:
                self._tidy_work(job_id)
                self._publish_state(job_id)
        else:
            log.error("job %s: its Ray task raised %s", job_id, failure.message)
            error = f"internal error: {failure.message}"
            if self.store.finish(job_id, attempt, db.FAILED, error=error):
                self._after_finish(job_id)
        self._free(slot)

    def _free(self, slot: _Slot) -> None:
        slot.job_id, slot.ref, slot.cancel_deadline, slot.pending = None, None, None, {}
        slot.aborting = slot.forced = False
        slot.viewer, slot.placement, slot.pid = None, None, None

    def _publish_results(self, job_id: str, attempt: int, data: bytes) -> str | None:
        """Unpack a task's results.zip into the job's results folder (one rename, as a local
        worker publishes); the error of a job whose results cannot be, else None."""
        from vslam.cluster.archive import ArchiveError, unpack_folder

        work = self.job_dir(job_id) / f".work-{attempt}"
        results = self.results_dir(job_id)
        try:
            shutil.rmtree(work, ignore_errors=True)
            unpack_folder(data, work)
            (work / RESULTS_ZIP).write_bytes(data)
            if results.exists():
                shutil.rmtree(results)
            os.replace(work, results)
        except (ArchiveError, OSError) as exc:
            shutil.rmtree(work, ignore_errors=True)
            log.error("job %s: its results cannot be stored: %s", job_id, exc)
            return f"the job's results could not be stored: {exc}"
        return None

    def _tidy_work(self, job_id: str) -> None:
        for work in self.job_dir(job_id).glob(".work-*"):
            shutil.rmtree(work, ignore_errors=True)

    def _dispatch(self) -> None:
        from vslam.cluster.archive import pack_folder

        for slot in self._slots:
            if slot.job_id is not None or slot.ref is not None:
                continue
            if self._stopping.is_set():
                return
            job = self.store.claim_next()
            if job is None:
                return
            task = self._task_for(job)
            extract_root = Path(task["extract_root"])
            task["sequence_rel"] = Path(task["sequence"]).relative_to(extract_root).as_posix()
            task["live_viewer"] = None
            try:
                inputs = pack_folder(extract_root)
                start_map = Path(task["start_map"]).read_bytes() if task["start_map"] else None
            except OSError as exc:
                if self.store.finish(
                    job["id"], job["attempt"], db.FAILED, error=f"cannot read its inputs: {exc}"
                ):
                    self._after_finish(job["id"])
                continue
            slot.ref = self._remote.remote(
                task, inputs, start_map, self._relay, self.settings.log_level
            )
            slot.job_id, slot.attempt, slot.cancel_deadline = job["id"], job["attempt"], None
            slot.last_write, slot.pending, slot.forced = 0.0, {}, False
            live = self.settings.live_viewer and job["mode"] == "slam"
            slot.viewer = LiveViewer("unavailable", note=NO_LIVE_VIEWER) if live else None
            log.info(
                "job %s -> Ray task (attempt %d, %d bytes of inputs)",
                job["id"],
                job["attempt"],
                len(inputs),
            )
            self._publish_state(job["id"])


def make_job_manager(settings: Settings, store: JobStore, hub: EventHub) -> JobManager:
    """The scheduler `settings.executor` names."""
    if settings.executor == "ray":
        return RayJobManager(settings, store, hub)
    return JobManager(settings, store, hub)
