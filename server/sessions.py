"""Live sessions: a stereo pipeline in its own process, fed frame by frame over a WebSocket.

Wire format of `WS /v1/sessions/{id}/stream` (see the README's "Service" section):

Client -> server, one **binary** message per stereo pair::

    [4 bytes: N, big-endian unsigned] [N bytes: UTF-8 JSON header] [left image] [right image]

    header = {"timestamp": 12.5,        # seconds, strictly increasing (required)
              "left": 48213,            # byte length of the left PNG/JPEG (required)
              "right": 47990,           # byte length of the right PNG/JPEG (required)
              "frame": 17}              # client's frame id, echoed back (optional)

Text messages are control messages: `{"type": "ping"}` -> `{"type": "pong"}`.

Server -> client, JSON text messages: `hello` once, then per frame exactly one of `pose`
(index, timestamp, status, keyframe, world_from_cam 4x4, tum [t x y z qx qy qz qw], timings,
counters) / `dropped` (the frame was discarded by backpressure) / `error` (the frame could not
be decoded or processed), plus `map`, `keyframe`, `lost`, `loop_closed`, `relocalized`,
`relocalization_failed` and `moving_objects` events as the pipeline emits them (before the
frame's `pose`).

Backpressure: one frame is in the pipeline, at most `session_queue_size` wait in front of it.
When a frame arrives and the queue is full, the *oldest* waiting frame is dropped (the
freshest frame wins) and `frames_dropped` is incremented; nothing queues without bound. If
the client stops reading replies, its reply queue fills, the pipeline waits, and new frames
are dropped the same way.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import multiprocessing as mp
import time
import uuid
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.models import iso
from server.options import SessionCreate
from server.settings import Settings
from server.slots import exit_description, stop_process
from vslam.client import encode_frame as encode_frame  # what a client sends (re-exported)

log = logging.getLogger(__name__)

MAX_HEADER_BYTES = 64 * 1024
#: A live session's memory is checked every this many processed frames.
MEMORY_CHECK_FRAMES = 10
#: Client frame ids are echoed back; they must fit an int64.
MAX_FRAME_ID = 2**63
REPLY_QUEUE = 256
CLOSE = object()  # sentinel in a stream's reply queue: close the WebSocket


class FramingError(ValueError):
    """A binary message does not follow the frame format."""


class SessionError(RuntimeError):
    """The session's worker failed (start-up error, crash, timeout)."""


class TooManySessions(RuntimeError):
    pass


@dataclass
class Frame:
    seq: int
    timestamp: float
    left: bytes
    right: bytes
    received: float  # perf_counter() at arrival


def parse_frame(data: bytes, default_seq: int) -> Frame:
    """Decode one binary stream message (see the module docstring).

    Raises:
        FramingError: with a message saying what is wrong.
    """
    if len(data) < 4:
        raise FramingError("binary message shorter than its 4-byte header length")
    n = int.from_bytes(data[:4], "big")
    if n == 0 or n > MAX_HEADER_BYTES or 4 + n > len(data):
        raise FramingError(f"bad header length {n} for a {len(data)}-byte message")
    try:
        header = json.loads(data[4 : 4 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FramingError(f"header is not UTF-8 JSON ({exc})") from None
    except RecursionError:
        raise FramingError("header is not JSON this server reads (nested too deep)") from None
    except ValueError as exc:  # an integer of more than sys.get_int_max_str_digits() digits
        raise FramingError(f"header holds a number too long to read ({str(exc)[:80]})") from None
    if not isinstance(header, dict):
        raise FramingError("header must be a JSON object")
    seq = header.get("frame", default_seq)
    if isinstance(seq, bool) or not isinstance(seq, int) or not -MAX_FRAME_ID <= seq < MAX_FRAME_ID:
        raise FramingError(f"header 'frame' must be a 64-bit integer, got {_short(seq)}")
    t = header.get("timestamp")
    if isinstance(t, bool) or not isinstance(t, int | float):
        raise FramingError("header needs a finite numeric 'timestamp' (seconds)")
    try:
        t = float(t)
    except OverflowError:  # an integer beyond the float range
        t = math.inf
    if not math.isfinite(t):
        raise FramingError(f"header needs a finite numeric 'timestamp' (seconds), got {_short(t)}")
    sizes = []
    for key in ("left", "right"):
        v = header.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise FramingError(f"header needs '{key}': the byte length of the {key} image")
        sizes.append(v)
    start = 4 + n
    if start + sizes[0] + sizes[1] != len(data):
        raise FramingError(
            f"header announces {sizes[0]} + {sizes[1]} image bytes but the message carries "
            f"{len(data) - start}"
        )
    left = data[start : start + sizes[0]]
    right = data[start + sizes[0] :]
    return Frame(seq, t, left, right, time.perf_counter())


def _short(value: Any) -> str:
    """A header value for a message: at most 40 characters."""
    text = repr(value) if not isinstance(value, int) or abs(value) < 10**30 else "a huge integer"
    return text if len(text) <= 40 else text[:37] + "..."


class LiveSession:
    """One live session; all methods run on the event loop."""

    def __init__(
        self, session_id: str, request: SessionCreate, settings: Settings, owner: str
    ) -> None:
        self.id = session_id
        self.owner = owner  # the tenant of the API key that created it
        self.request = request
        self.settings = settings
        self.preset = request.preset or "default"
        self.state = "starting"
        self.error: str | None = None
        self.created_at = time.time()
        self.last_activity = time.monotonic()
        self.frames_received = 0
        self.frames_processed = 0
        self.frames_dropped = 0
        self.frames_failed = 0
        self.keyframes = 0
        self.landmarks = 0
        self.loops = 0
        self.relocalized = 0
        self.moving_objects = 0
        self.last_status: str | None = None
        self.last_pose: list[list[float]] | None = None
        self.limit_reached: str | None = None  # why it takes no more frames
        self._pending: deque[Frame] = deque()
        self._wakeup = asyncio.Event()
        self._io_lock = asyncio.Lock()
        self._out: asyncio.Queue | None = None
        self._proc: Any = None
        self._conn: Any = None
        self._pump_task: asyncio.Task | None = None
        self._fail_task: asyncio.Task | None = None
        # The session's own I/O thread: blocking pipe calls never hold the event loop, and
        # sessions never compete with each other (or the API) for the shared thread pool.
        self._executor = ThreadPoolExecutor(1, thread_name_prefix=f"session-{session_id[:8]}")

    def _in_thread(self, fn: Any, *args: Any) -> asyncio.Future:
        return asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        ctx = mp.get_context("spawn")
        from server.workers.session_process import session_worker_main

        parent_end, child_end = ctx.Pipe(duplex=True)
        options = self.request.model_dump(exclude={"calibration"})
        options["preset"] = self.preset
        self._proc = ctx.Process(
            target=session_worker_main,
            args=(
                child_end,
                self.request.calibration.model_dump(),
                options,
                self.settings.log_level,
            ),
            name=f"vslam-session-{self.id[:8]}",
            daemon=True,
        )
        await self._in_thread(self._proc.start)
        child_end.close()
        self._conn = parent_end
        try:
            reply = await self._in_thread(
                self._recv, parent_end, self.settings.session_start_timeout_s
            )
        except SessionError:
            await self.close("failed")
            raise
        if reply[0] != "ready":
            await self.close("failed")
            raise SessionError(f"the session could not start: {reply[1]}")
        self.state = "ready"
        self._pump_task = asyncio.create_task(self._pump(), name=f"session-pump-{self.id[:8]}")
        log.info("session %s ready (pid %d)", self.id, self._proc.pid)

    async def close(self, state: str = "closed") -> None:
        """End the session: stop the pump, close the stream, stop the process."""
        if self.state in ("closed", "failed") and self._proc is None:
            return
        self.state = state
        if self._pump_task is not None:
            self._pump_task.cancel()
            self._pump_task = None
        if self._out is not None:
            self._put_nowait(CLOSE, force=True)
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            # Through the session's I/O thread: queued behind a call in flight, never
            # interleaved with it on the pipe.
            self._executor.submit(_quietly, conn.send, ("stop",))
        if proc is not None:
            # Not on the I/O thread (which may wait on the worker): join, then terminate.
            await asyncio.to_thread(stop_process, proc, 3, 3)
        if conn is not None:
            self._executor.submit(_quietly, conn.close)
        self._executor.shutdown(wait=False)
        log.info("session %s %s", self.id, state)

    def touch(self) -> None:
        self.last_activity = time.monotonic()

    # ------------------------------------------------------------------ stream side
    @property
    def streaming(self) -> bool:
        return self._out is not None

    def attach(self) -> asyncio.Queue:
        """The reply queue of a new stream (one stream at a time)."""
        assert self._out is None
        self._out = asyncio.Queue(REPLY_QUEUE)
        if self.state == "ready":
            self.state = "streaming"
        self.touch()
        return self._out

    def detach(self, queue: asyncio.Queue) -> None:
        if self._out is not queue:
            return
        self._out = None
        while not queue.empty():  # unblock a pump waiting to put into it
            queue.get_nowait()
        if self.state == "streaming":
            self.state = "ready"
        self.touch()

    def submit(self, frame: Frame) -> None:
        """Queue a frame for the pipeline; drops the oldest waiting one when the queue is full."""
        self.touch()
        self.frames_received += 1
        if self.state not in ("ready", "streaming"):
            self._put_nowait(
                {"type": "error", "frame": frame.seq, "error": f"session {self.state}"}
            )
            return
        if self.limit_reached is not None:
            self.frames_failed += 1
            self._put_nowait(
                {"type": "error", "frame": frame.seq, "error": self.limit_reached, "limit": True}
            )
            return
        if len(self._pending) >= self.settings.session_queue_size:
            old = self._pending.popleft()
            self.frames_dropped += 1
            self._put_nowait(
                {
                    "type": "dropped",
                    "frame": old.seq,
                    "timestamp": old.timestamp,
                    "dropped": self.frames_dropped,
                }
            )
        self._pending.append(frame)
        self._wakeup.set()

    def report(self, message: dict[str, Any]) -> None:
        """Send a message to the attached stream (if any) without waiting."""
        self._put_nowait(message)

    def _put_nowait(self, message: Any, force: bool = False) -> None:
        out = self._out
        if out is None:
            return
        try:
            out.put_nowait(message)
        except asyncio.QueueFull:
            if force:
                out.get_nowait()
                out.put_nowait(message)

    async def _emit(self, message: dict[str, Any]) -> None:
        out = self._out
        if out is not None:
            await out.put(message)  # waits when the client does not read: backpressure

    # ------------------------------------------------------------------ worker side
    def _exited(self) -> SessionError:
        """The error of a worker whose pipe broke, with its exit code."""
        code = None
        if self._proc is not None:
            self._proc.join(timeout=5)  # the pipe closes a moment before the process is reaped
            code = self._proc.exitcode
        return SessionError(f"the session worker exited ({exit_description(code)})")

    def _recv(self, conn: Any, timeout: float) -> tuple:
        try:
            if not conn.poll(timeout):
                raise SessionError(f"the session worker did not answer within {timeout:.0f} s")
            return conn.recv()
        except (EOFError, OSError):
            raise self._exited() from None

    def _call(self, conn: Any, message: tuple, timeout: float) -> tuple:
        try:
            conn.send(message)
        except OSError:  # a broken pipe: the worker is gone, say how it ended
            raise self._exited() from None
        return self._recv(conn, timeout)

    async def _roundtrip(self, message: tuple) -> tuple:
        async with self._io_lock:
            conn = self._conn
            if conn is None:
                raise SessionError(f"session {self.state}")
            try:
                return await self._in_thread(
                    self._call, conn, message, self.settings.session_frame_timeout_s
                )
            except SessionError as exc:
                self.error = str(exc)
                log.error("session %s: %s", self.id, exc)
                self._fail_task = asyncio.get_running_loop().create_task(self._fail())
                raise

    async def _fail(self) -> None:
        self.report({"type": "error", "fatal": True, "error": self.error})
        await self.close("failed")

    async def snapshot(self, what: str) -> bytes:
        """The trajectory ('tum' | 'kitti' | 'euroc') or map ('map', PLY bytes) so far."""
        self.touch()
        reply = await self._roundtrip(("snapshot", what))
        if reply[0] != "snapshot":
            raise SessionError(str(reply[1]))
        return reply[1]

    async def _pump(self) -> None:
        while True:
            await self._wakeup.wait()
            if not self._pending:
                self._wakeup.clear()
                continue
            frame = self._pending.popleft()
            started = time.perf_counter()
            try:
                reply = await self._roundtrip(
                    ("frame", frame.seq, frame.timestamp, frame.left, frame.right)
                )
            except SessionError:
                return
            payload = reply[1]
            message = payload["reply"]
            now = time.perf_counter()
            if message.get("type") == "pose":
                self.frames_processed += 1
                self._check_limits()
                self.last_status = message.get("status")
                self.last_pose = message.get("world_from_cam")
                self.keyframes = message.get("keyframes", self.keyframes)
                self.landmarks = message.get("landmarks", self.landmarks)
                self.loops = message.get("loops", self.loops)
                self.relocalized = message.get("relocalized", self.relocalized)
                self.moving_objects = message.get("moving_objects", self.moving_objects)
                message["queue_ms"] = round(1e3 * (started - frame.received), 3)
                message["latency_ms"] = round(1e3 * (now - frame.received), 3)
                message["dropped"] = self.frames_dropped
            else:
                self.frames_failed += 1
            for event in payload.get("events", ()):
                await self._emit(event)
            await self._emit(message)

    def _check_limits(self) -> None:
        """After a processed frame: stop taking frames once the session has processed
        `session_max_frames` or its processes hold more than `session_max_memory_mb`
        (checked after the first frame, then every `MEMORY_CHECK_FRAMES` frames)."""
        settings = self.settings
        if self.frames_processed >= settings.session_max_frames:
            self.limit_reached = (
                f"the session has processed {self.frames_processed} frames, its limit "
                "(VSLAM_SESSION_MAX_FRAMES); download its trajectory and map, and start a new "
                "session"
            )
        elif self._proc is not None and self.frames_processed % MEMORY_CHECK_FRAMES in (0, 1):
            rss = tree_rss_mb(self._proc.pid)
            if rss is not None and rss > settings.session_max_memory_mb:
                self.limit_reached = (
                    f"the session's processes hold {rss:.0f} MB after {self.frames_processed} "
                    f"frames, over its {settings.session_max_memory_mb:.0f} MB limit "
                    "(VSLAM_SESSION_MAX_MEMORY_MB); download its trajectory and map, and start "
                    "a new session"
                )
        if self.limit_reached is not None:
            log.warning("session %s takes no more frames: %s", self.id, self.limit_reached)

    # ------------------------------------------------------------------ view
    def info(self) -> dict[str, Any]:
        base = f"/v1/sessions/{self.id}"
        return {
            "id": self.id,
            "owner": self.owner,
            "state": self.state,
            "preset": self.preset,
            "calibration": self.request.calibration.model_dump(),
            "created_at": iso(self.created_at),
            "streaming": self.streaming,
            "frames_received": self.frames_received,
            "frames_processed": self.frames_processed,
            "frames_dropped": self.frames_dropped,
            "frames_failed": self.frames_failed,
            "keyframes": self.keyframes,
            "landmarks": self.landmarks,
            "loops": self.loops,
            "relocalized": self.relocalized,
            "moving_objects": self.moving_objects,
            "last_status": self.last_status,
            "last_pose": self.last_pose,
            "error": self.error,
            "limit_reached": self.limit_reached,
            "queue_size": self.settings.session_queue_size,
            "links": {
                "self": base,
                "stream": f"{base}/stream",
                "trajectory": f"{base}/trajectory?format=tum",
                "map": f"{base}/map.ply",
            },
        }


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def tree_rss_mb(pid: int) -> float | None:
    """Resident memory of process `pid` and its children, MB (Linux /proc; None elsewhere)."""
    own = _rss_mb(pid)
    if own is None:
        return None
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        children = []
    return own + sum(_rss_mb(int(c)) or 0.0 for c in children)


def _quietly(fn: Any, *args: Any) -> None:
    try:
        fn(*args)
    except OSError:
        pass


class SessionManager:
    """The open live sessions (in memory: a session does not survive a server restart)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._sessions: dict[str, LiveSession] = {}
        self._reaper: asyncio.Task | None = None

    def start(self) -> None:
        self._reaper = asyncio.create_task(self._reap(), name="session-reaper")

    def __len__(self) -> int:
        return len(self._sessions)

    def get(self, session_id: str) -> LiveSession | None:
        return self._sessions.get(session_id)

    def all(self) -> list[LiveSession]:
        return sorted(self._sessions.values(), key=lambda s: s.created_at)

    async def create(self, request: SessionCreate, owner: str) -> LiveSession:
        """Start a session for tenant `owner`; TooManySessions beyond its
        `max_sessions_per_tenant` or the server's `max_sessions`."""
        mine = sum(1 for s in self._sessions.values() if s.owner == owner)
        per_tenant = min(self.settings.max_sessions_per_tenant, self.settings.max_sessions)
        if mine >= per_tenant:
            raise TooManySessions(
                f"your tenant has {mine} live session(s) open; the per-tenant limit is {per_tenant}"
            )
        if len(self._sessions) >= self.settings.max_sessions:  # other tenants' count untold
            raise TooManySessions(
                "the server has as many live sessions open as it allows; try again later"
            )
        session = LiveSession(uuid.uuid4().hex, request, self.settings, owner)
        self._sessions[session.id] = session
        try:
            await session.start()
        except BaseException:
            self._sessions.pop(session.id, None)
            raise
        return session

    async def close(self, session_id: str) -> bool:
        session = self._sessions.pop(session_id, None)
        if session is None:
            return False
        await session.close("closed")
        return True

    async def close_all(self) -> None:
        if self._reaper is not None:
            self._reaper.cancel()
        for session_id in list(self._sessions):
            await self.close(session_id)

    async def _reap(self) -> None:
        timeout = self.settings.session_idle_timeout_s
        while True:
            await asyncio.sleep(min(10.0, timeout / 4))
            now = time.monotonic()
            for session in list(self._sessions.values()):
                idle = now - session.last_activity
                if not session.streaming and idle > timeout:
                    log.info(
                        "closing session %s (state %s, idle %.0f s)",
                        session.id,
                        session.state,
                        idle,
                    )
                    await self.close(session.id)
