"""The worker slots of the job scheduler (`server.jobs`, `server.ray_jobs`): what the
dispatcher knows of each worker and its job, the live viewer it reports, and how a worker's
end is described and brought about."""

from __future__ import annotations

from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

__all__ = ["LiveViewer", "describe_error", "exit_description", "stop_process"]


def describe_error(exc: BaseException) -> str:
    """`Type: message`, the message cut to 300 characters."""
    return f"{type(exc).__name__}: {str(exc)[:300]}"


def exit_description(code: int | None) -> str:
    """A worker's exit code as messages give it: "exit code 3", "exit code -9" (a signal), or
    "exit code unknown" when it has not been reaped (never "exit code None")."""
    return "exit code unknown" if code is None else f"exit code {code}"


@dataclass(frozen=True)
class LiveViewer:
    """The live viewer of a running job, as its worker last reported it.

    state: "starting" (not reported yet), "live" (`url` serves it), "unavailable" (it could not
    start; `note` says why) or "closed" (the job is ending).
    """

    state: str
    url: str | None = None
    note: str | None = None


@dataclass(eq=False)
class _Slot:
    index: int
    process: Any = None  # SpawnProcess
    conn: Connection | None = None
    ready: bool = False
    job_id: str | None = None
    attempt: int = 0
    cancel_deadline: float | None = None
    aborting: bool = False
    last_write: float = 0.0
    pending: dict[str, Any] = field(default_factory=dict)
    failures: int = 0
    respawn_at: float = 0.0
    pid: int | None = None
    viewer: LiveViewer | None = None
    # The Ray executor's (`server.ray_jobs`): the task's ObjectRef, whether it was
    # force-canceled, and the node running it.
    ref: Any = None
    forced: bool = False
    placement: dict[str, Any] | None = None
    # Why the running job is failed whatever its worker reports (a store write failed, the
    # dispatcher failed on it); None: the worker's report stands.
    failure: str | None = None


def stop_process(proc: Any, wait_s: float, escalate_s: float) -> None:
    """Give a child process `wait_s` seconds to exit, then terminate it, then kill it, waiting
    `escalate_s` seconds after each step."""
    proc.join(timeout=wait_s)
    for stop in (proc.terminate, proc.kill):
        if not proc.is_alive():
            return
        stop()
        proc.join(timeout=escalate_s)
