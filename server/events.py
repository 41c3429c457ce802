"""Fan-out of job events from the dispatcher thread to WebSocket subscribers on the event loop."""

from __future__ import annotations

import asyncio
import logging
import threading
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

SUBSCRIBER_QUEUE = 2048


@dataclass(eq=False)
class Subscription:
    """One WebSocket's view of a job: a bounded queue; events beyond it are dropped (counted)."""

    job_id: str
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(SUBSCRIBER_QUEUE))
    dropped: int = 0


class EventHub:
    """`publish` may be called from any thread; delivery happens on the bound event loop."""

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subs: dict[str, set[Subscription]] = {}
        self._lock = threading.Lock()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def subscribe(self, job_id: str) -> Subscription:
        sub = Subscription(job_id)
        with self._lock:
            self._subs.setdefault(job_id, set()).add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            subs = self._subs.get(sub.job_id)
            if subs is not None:
                subs.discard(sub)
                if not subs:
                    del self._subs[sub.job_id]

    def publish(self, job_id: str, event: dict[str, Any]) -> None:
        with self._lock:
            if not self._subs.get(job_id):
                return
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._deliver, job_id, event)
        except RuntimeError:  # loop closed between the check and the call
            pass

    def _deliver(self, job_id: str, event: dict[str, Any]) -> None:
        with self._lock:
            subs = list(self._subs.get(job_id, ()))
        for sub in subs:
            try:
                sub.queue.put_nowait(event)
            except asyncio.QueueFull:
                if event.get("type") == "state":  # state changes must get through
                    try:
                        sub.queue.get_nowait()
                    except asyncio.QueueEmpty:
                        pass
                    sub.queue.put_nowait(event)
                sub.dropped += 1
