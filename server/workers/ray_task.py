"""A job as a Ray task (`VSLAM_EXECUTOR=ray`), and the actor that carries its events.

The task runs on any node of the cluster. Its inputs (the extracted sequence, the start map)
come as bytes through Ray's object store and are unpacked into a private temporary folder on
that node; its results go back the same way, as the `results.zip` the local worker would have
published, which the API node unpacks into the job's results folder. No folder is shared
between nodes.

Events (progress, poses, keyframes, ...) go to an `EventRelay` actor on the API's node, in
batches a few times a second, as the messages a local worker sends through its pipe
(`server.workers`). The last batch is acknowledged before the task returns, so the API has every
event of a job before its outcome.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from server.workers.common import RESULTS_ZIP, START_MAP

log = logging.getLogger(__name__)

#: Events are sent at least this often (seconds), or when this many are waiting.
FLUSH_INTERVAL_S = 0.2
FLUSH_EVENTS = 200


class EventRelay:
    """A Ray actor: the mailbox between job tasks and the API's dispatcher.

    Messages are tuples of the local workers' format: `("event", job_id, attempt, event)` and
    `("placement", job_id, attempt, node_ip, node_id, pid)`.
    """

    def __init__(self) -> None:
        self._messages: list[tuple] = []

    def push(self, messages: list[tuple]) -> int:
        """Append `messages`; returns how many are waiting."""
        self._messages.extend(messages)
        return len(self._messages)

    def drain(self) -> list[tuple]:
        """Every message waiting, oldest first (and forget them)."""
        out, self._messages = self._messages, []
        return out


class _Sender:
    """Batches a task's messages to the relay (fire and forget; `flush(wait=True)` waits for
    the relay to have them)."""

    def __init__(self, relay: Any, job_id: str, attempt: int) -> None:
        self.relay, self.job_id, self.attempt = relay, job_id, attempt
        self.buffer: list[tuple] = []
        self.last = time.monotonic()

    def event(self, event: dict[str, Any]) -> None:
        self.buffer.append(("event", self.job_id, self.attempt, event))
        if len(self.buffer) >= FLUSH_EVENTS or time.monotonic() - self.last > FLUSH_INTERVAL_S:
            self.flush()

    def send(self, message: tuple) -> None:
        self.buffer.append(message)
        self.flush()

    def flush(self, wait: bool = False) -> None:
        self.last = time.monotonic()
        if not self.buffer and not wait:
            return
        ref = self.relay.push.remote(self.buffer)
        self.buffer = []
        if wait:
            from vslam.cluster.ray_adapter import import_ray

            import_ray().get(ref)


def run_ray_job(
    task: dict[str, Any],
    inputs: bytes,
    start_map: bytes | None,
    relay: Any,
    log_level: str = "info",
) -> dict[str, Any]:
    """Run one job (SLAM or SfM) on this node; returns {"state", "error", "fields", "results"}
    with `results` the bytes of its results.zip (None when it published none).

    `task` is what a local worker gets (`JobManager._task_for`); its paths are replaced by
    ones in a temporary folder here. `inputs`: the job's extracted sequence folder, packed
    (`vslam.cluster.archive`); `task["sequence"]` is taken relative to it.
    """
    from server.workers.job_process import run_job
    from vslam.cluster.archive import unpack_folder
    from vslam.cluster.ray_adapter import current_node

    # Not `init_process`: it ignores SIGINT, which is how `ray.cancel` stops a task.
    for name in ("server", "vslam"):
        logging.getLogger(name).setLevel(getattr(logging, log_level.upper(), logging.INFO))
    root = Path(tempfile.mkdtemp(prefix="vslam-job-"))
    sender = _Sender(relay, task["job_id"], task["attempt"])
    try:
        node_ip, node_id = current_node()
        sender.send(("placement", task["job_id"], task["attempt"], node_ip, node_id, os.getpid()))
        extract_root = root / "sequence"
        unpack_folder(inputs, extract_root)
        local = dict(task)
        local["sequence"] = str(extract_root / task["sequence_rel"])
        local["extract_root"] = str(extract_root)
        local["work_dir"] = str(root / ".work")
        local["results_dir"] = str(root / "results")
        local["live_viewer"] = None
        if start_map is not None:
            (root / START_MAP).write_bytes(start_map)
            local["start_map"] = str(root / START_MAP)
        state, error, fields = run_job(local, sender.event, lambda: False)
        sender.flush(wait=True)
        zipped = root / "results" / RESULTS_ZIP
        return {
            "state": state,
            "error": error,
            "fields": fields,
            "results": zipped.read_bytes() if zipped.is_file() else None,
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
