"""Decode frames ahead of tracking in a thread, a bounded few at a time.

Image decoding (cv2.imread, PNG) releases the GIL, so a reader thread overlaps it with the
front end's work on the previous frame. The queue is bounded: the reader is never more than
`depth` frames ahead, so memory stays a few frames. Frames come out in the source's order, and
an exception the source raises comes out at the position it was raised, in the caller's
thread, after the frames before it.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from types import TracebackType
from typing import Generic, TypeVar

__all__ = ["Prefetcher"]

T = TypeVar("T")

_POLL_S = 0.05  # how often a blocked reader looks at the stop flag


class Prefetcher(Generic[T]):
    """Iterate `source` through a reader thread that stays at most `depth` items ahead.

    Use as a context manager (or call `close`) so the reader stops when the caller stops early.

    Args:
        source: any iterable (e.g. a `StereoSequence`).
        depth: items decoded ahead (>= 1).
    """

    def __init__(self, source: Iterable[T], depth: int = 3) -> None:
        if depth < 1:
            raise ValueError(f"prefetch depth must be >= 1, got {depth}")
        self._queue: queue.Queue[tuple[str, object]] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(
            target=self._read, args=(iter(source),), name="vslam-prefetch", daemon=True
        )
        self._thread.start()

    def _put(self, item: tuple[str, object]) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _read(self, it: Iterator[T]) -> None:
        while not self._stop.is_set():
            try:
                item = next(it)
            except StopIteration:
                self._put(("end", None))
                return
            except Exception as exc:  # handed to the caller's thread, raised there  # noqa: BLE001
                self._put(("error", exc))
                return
            if not self._put(("item", item)):
                return

    def __iter__(self) -> Prefetcher[T]:
        return self

    def __next__(self) -> T:
        if self._done:
            raise StopIteration
        kind, value = self._queue.get()
        if kind == "item":
            return value  # type: ignore[return-value]
        self._done = True
        self._thread.join()
        if kind == "error":
            assert isinstance(value, Exception)
            raise value
        raise StopIteration

    @property
    def alive(self) -> bool:
        """The reader thread is still running."""
        return self._thread.is_alive()

    def close(self) -> None:
        """Stop the reader and wait for it (it finishes the item it is decoding)."""
        self._stop.set()
        self._done = True
        while True:  # unblock a reader waiting on a full queue
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join()

    def __enter__(self) -> Prefetcher[T]:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
