"""The back end in its own process, beside tracking (parallel mode).

GTSAM's Python bindings hold the GIL while they optimise, so a thread cannot run the back end
beside tracking; a process can. `BackendProcess` starts a Python child running `main` here (a
`MappingWorker` serving one end of a socket pair) and talks to it only in
:mod:`vslam.pipeline.messages` (arrays with ids, pickled by `multiprocessing.connection`).
Tracking never waits for it:

- keyframes go out through a sender thread, so a busy back end never blocks `submit`;
- keyframes that queued up while an update ran go into the next update together;
- `poll` returns the corrections that have arrived, without blocking.

A process started with ``subprocess`` rather than ``multiprocessing`` also runs under the
service's daemonic job and session processes, which may not have children of their own. When
the back-end process dies (killed, out of memory), `poll` reports it and starts a new one seeded
from tracking's mirror of the map, which holds every keyframe sent so far. An exception raised
inside mapping is not a death: it comes back with its traceback and is raised here. Neither is
a send that fails while the process lives (a broken pipe at our end): the next call raises it
with its reason, and the process is stopped.
"""

from __future__ import annotations

import logging
import os
import queue
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from multiprocessing import Pipe
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vslam.geometry.camera import StereoCamera
from vslam.map import SlamMap
from vslam.map.codec import decode_slam_map, encode_slam_map
from vslam.pipeline.messages import (
    Correction,
    KeyframeMessage,
    MapState,
    Ready,
    StartMessage,
    StateRequest,
    StopMessage,
    WorkerFailed,
)

if TYPE_CHECKING:
    from vslam.pipeline.config import PipelineConfig

log = logging.getLogger(__name__)

__all__ = ["BackendProcess", "BackendProcessError"]

_DEAD = (EOFError, BrokenPipeError, ConnectionResetError)
# After a failed send, how long (s) a peer may take to exit before the failure counts as the
# pipe's, not as the process's death.
_DYING_S = 2.0
_CHILD = "import sys; from vslam.pipeline.backend_process import main; sys.exit(main(sys.argv[1:]))"


class BackendProcessError(RuntimeError):
    """Mapping raised an exception in the back-end process, or the process kept dying."""


class BackendProcess:
    """A mapping worker in a child process, fed keyframes and polled for corrections.

    Args:
        camera: the stereo calibration.
        config: the pipeline configuration the worker builds its back end from.
        start_map: a saved map to start from (seeded into the back end), or None.
        snapshot: returns tracking's mirror of the map; a restarted process is seeded from it.
        max_restarts: deaths survived before `BackendProcessError` is raised.
        on_restart: called with (reason, keyframes re-seeded) after each restart.
    """

    def __init__(
        self,
        camera: StereoCamera,
        config: PipelineConfig,
        start_map: SlamMap | None,
        snapshot: Callable[[], SlamMap],
        *,
        max_restarts: int = 3,
        on_restart: Callable[[str, int], None] | None = None,
    ) -> None:
        self.camera = camera
        self.config = config
        self.snapshot = snapshot
        self.max_restarts = max_restarts
        self.on_restart = on_restart
        self.restarts = 0
        self.submitted = 0  # keyframes sent
        self.covered = 0  # keyframes the received corrections covered
        self.disparity_offset = 0.0
        self._closed = False
        self._early: list[Any] = []  # arrived during wait_ready
        self.ready = False  # the current process has built its back end
        self._launch(start_map, seeded=start_map is not None)

    # ------------------------------------------------------------------ process
    def _launch(self, slam_map: SlamMap | None, seeded: bool) -> None:
        ours, theirs = Pipe(duplex=True)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # the same vslam as ours
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self.ready = False
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            env=env,
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        self._conn = ours
        self._outbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._send_failure = _SendFailure()
        self._sender = threading.Thread(
            target=_send_loop,
            args=(ours, self._outbox, self._send_failure),
            name="vslam-backend-send",
            daemon=True,
        )
        self._sender.start()
        encoded = encode_slam_map(slam_map) if slam_map is not None and len(slam_map) else None
        seeded = seeded and encoded is not None
        offset = self.disparity_offset if seeded else 0.0
        self._outbox.put(StartMessage(self.camera, self.config, encoded, seeded, offset))
        log.info("back end started in process %d", self._proc.pid)

    @property
    def pid(self) -> int:
        """The back-end process id (changes at a restart)."""
        return self._proc.pid

    @property
    def waiting(self) -> int:
        """Keyframes sent that no correction has covered yet (the back end's lag)."""
        return self.submitted - self.covered

    def submit(self, message: KeyframeMessage) -> None:
        """Queue a keyframe for mapping; never blocks.

        Raises:
            BackendProcessError: an earlier message could not be sent (the reason is chained).
        """
        restarts = self.restarts
        self._check_sender()
        self.disparity_offset = message.disparity_offset
        if self.restarts != restarts:
            # Restarted just now from the mirror, which holds this keyframe already (tracking
            # adds a keyframe to its mirror before submitting it): sent again, the new process
            # failed with "keyframe N was already added".
            return
        self.submitted += 1
        self._outbox.put(message)

    def poll(self) -> list[Correction]:
        """The corrections that have arrived (oldest first), without waiting. A dead back end
        is restarted from the map mirror first."""
        self._check_sender()
        out: list[Correction] = self._early
        self._early = []
        try:
            while self._conn.poll(0):
                out.append(self._take(self._conn.recv()))
        except _DEAD:
            pass
        if self._proc.poll() is not None:
            self._restart()
        return [c for c in out if isinstance(c, Correction)]

    def state(
        self, iterations: int = 0, timeout_s: float = 600.0
    ) -> tuple[list[Correction], MapState]:
        """Wait for mapping to take every keyframe sent, run `iterations` extra back-end
        iterations, and return the corrections on the way and the whole map.

        Raises:
            BackendProcessError: mapping failed, a message could not be sent to it, or it gave
                no answer within `timeout_s`.
        """
        self._check_sender()
        self._outbox.put(StateRequest(iterations))
        out: list[Correction] = [c for c in self._early if isinstance(c, Correction)]
        self._early = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if self._conn.poll(0.2):
                    item = self._take(self._conn.recv())
                    if isinstance(item, MapState):
                        return out, item
                    if isinstance(item, Correction):
                        out.append(item)
                    continue
            except _DEAD:
                pass
            if self._proc.poll() is not None:
                self._restart()
                self._outbox.put(StateRequest(iterations))
            elif self._send_failure.error is not None:
                self._check_sender()
                self._outbox.put(StateRequest(iterations))  # it died, and was restarted
        raise BackendProcessError(f"the back end gave no map within {timeout_s:.0f} s")

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        """Wait until the back end is built (Python and GTSAM imported, a seed map loaded);
        False if it is not within `timeout_s`. Corrections that arrive meanwhile are kept for
        the next `poll`."""
        deadline = time.monotonic() + timeout_s
        while not self.ready and time.monotonic() < deadline:
            try:
                if self._conn.poll(0.05):
                    self._early.append(self._take(self._conn.recv()))
                    continue
            except _DEAD:
                pass
            if self._proc.poll() is not None:
                self._restart()
            else:
                self._check_sender()
        return self.ready

    def _check_sender(self) -> None:
        """Raise the sender's failure, if it had one; a peer that died (which breaks the pipe
        too) is restarted instead, as `poll` would.

        Raises:
            BackendProcessError: a message could not be sent while the process lives; the
                process is stopped, and the send's exception is chained.
        """
        error = self._send_failure.error
        if error is None:
            return
        if not self._closed:
            try:  # a peer that is dying breaks the pipe a moment before it can be reaped
                self._proc.wait(timeout=_DYING_S)
            except subprocess.TimeoutExpired:
                self.close()
            else:
                self._restart()
                return
        raise BackendProcessError(
            f"sending to the back-end process failed: {type(error).__name__}: {error}"
        ) from error

    def _take(self, item: Any) -> Any:
        if isinstance(item, Ready):
            self.ready = True
            return item
        if isinstance(item, WorkerFailed):
            self.close()
            raise BackendProcessError(
                f"the back end failed: {item.kind}: {item.message}\n{item.traceback}"
            )
        if isinstance(item, Correction):
            self.covered += len(item.keyframes)
        return item

    def _restart(self) -> None:
        code = self._proc.returncode
        reason = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        self._conn.close()
        self._outbox.put(None)
        if self.restarts >= self.max_restarts:
            raise BackendProcessError(
                f"the back-end process died ({reason}) after {self.restarts} restarts"
            )
        self.restarts += 1
        mirror = self.snapshot()
        log.warning(
            "the back-end process died (%s); restarting it from the map (%d keyframes)",
            reason,
            len(mirror),
        )
        self._launch(mirror, seeded=True)
        self.covered = self.submitted  # every keyframe sent is in the seed
        if self.on_restart is not None:
            self.on_restart(reason, len(mirror))

    def close(self) -> None:
        """Stop the process (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._outbox.put(StopMessage())
        self._outbox.put(None)
        if self._send_failure.error is not None and self._proc.poll() is None:
            self._proc.kill()  # the stop message cannot reach it
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            log.warning("the back-end process did not stop; killing it")
            self._proc.kill()
            self._proc.wait()
        self._conn.close()


class _SendFailure:
    """What ended a sender thread early: the exception, or None while it runs (or ended as told).

    The thread writes `error` once; the caller's thread reads it (a plain attribute: the GIL
    makes the one write and the reads atomic)."""

    def __init__(self) -> None:
        self.error: BaseException | None = None


def _send_loop(conn: Connection, outbox: queue.SimpleQueue[Any], failure: _SendFailure) -> None:
    """Send queued messages until None. A failed send is recorded in `failure` and ends the
    loop: the caller's next `submit`, `poll`, `state` or `wait_ready` raises it (or restarts
    the process, if it died: a dead peer breaks the pipe too)."""
    while True:
        message = outbox.get()
        if message is None:
            return
        try:
            conn.send(message)
        except Exception as exc:  # a pipe error, or a message that does not pickle: re-raised
            # (chained) by the caller's next call, so none is lost
            log.error("sending to the back-end process failed: %r", exc)
            failure.error = exc
            return


# ---------------------------------------------------------------------- the child's side
def serve(conn: Connection) -> None:
    """Run a mapping worker on `conn` until told to stop or the parent goes away."""
    from vslam.pipeline.mapping_worker import MappingWorker

    start = conn.recv()
    assert isinstance(start, StartMessage)
    if start.config.backend_nice:
        os.nice(
            start.config.backend_nice
        )  # tracking first: the back end takes the CPU tracking leaves
    slam_map = decode_slam_map(start.start_map, "the seed map") if start.start_map else None
    worker = MappingWorker(
        start.camera,
        start.config,
        slam_map,
        seed=start.seeded,
        parallel=True,
        disparity_offset=start.disparity_offset,
    )
    conn.send(Ready(os.getpid()))
    pending: deque[Any] = deque()
    while True:
        if not pending:
            pending.append(conn.recv())
        while conn.poll(0):
            pending.append(conn.recv())
        batch: list[KeyframeMessage] = []
        while pending and isinstance(pending[0], KeyframeMessage):
            batch.append(pending.popleft())
        if batch:
            for correction in worker.handle(batch):
                conn.send(correction)
            continue
        message = pending.popleft()
        if isinstance(message, StopMessage):
            return
        if isinstance(message, StateRequest):
            conn.send(worker.state(message.iterations))


def main(argv: list[str]) -> int:
    """Entry point of the child process: argv = [file descriptor of its socket end]."""
    logging.basicConfig(level=logging.WARNING)
    conn = Connection(int(argv[0]))
    try:
        serve(conn)
    except _DEAD:
        return 0  # the parent went away: nothing left to map for
    except Exception as exc:  # report every failure to the parent, which raises it
        conn.send(WorkerFailed(type(exc).__name__, str(exc), traceback.format_exc()))
        return 1
    return 0
