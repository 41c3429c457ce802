"""Progress reporting and stop requests of an SfM run (`vslam.sfm.run_sfm`).

`Progress` maps each stage's own fraction onto one overall fraction that only grows;
`StopWatcher` turns a `should_stop()` callback into pycolmap's CancellationToken.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import pycolmap

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, float], None]
StopCallback = Callable[[], bool]

#: Overall progress fraction at the start and end of each stage.
STAGES: dict[str, tuple[float, float]] = {
    "extract": (0.0, 0.55),
    "match": (0.55, 0.70),
    "map": (0.70, 0.97),
    "write": (0.97, 1.0),
}


class Progress:
    """Maps per-stage fractions to an overall fraction and calls the user's callback safely."""

    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback
        self.last = 0.0

    def __call__(self, stage: str, fraction: float = 0.0) -> None:
        lo, hi = STAGES.get(stage, (1.0, 1.0))
        value = max(self.last, min(1.0, lo + (hi - lo) * min(max(fraction, 0.0), 1.0)))
        self.last = value
        if self.callback is None:
            return
        try:
            self.callback(stage, value)
        except Exception:  # a broken progress sink must not break the reconstruction
            log.exception("progress callback failed")


class StopWatcher:
    """Polls `should_stop` in a thread and cancels pycolmap's CancellationToken when it is True.

    pycolmap releases the GIL during feature extraction and mapping (which the token can cancel);
    exhaustive/sequential matching holds it, so a stop request is seen after matching ends.
    The global mapper takes no token: a stop request during it is seen when it returns.
    """

    def __init__(self, should_stop: StopCallback | None, period_s: float = 0.1) -> None:
        self.should_stop = should_stop
        self.token = pycolmap.CancellationToken()
        self.period_s = period_s
        self.stopped = False
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> bool:
        """True once a stop was requested (asks `should_stop` until then)."""
        if not self.stopped and self.should_stop is not None:
            try:
                if self.should_stop():
                    self.stopped = True
                    self.token.cancel()
            except Exception:
                log.exception("should_stop callback failed")
        return self.stopped

    def _run(self) -> None:
        while not self._done.wait(self.period_s):
            if self.poll():
                return

    def __enter__(self) -> StopWatcher:
        if self.should_stop is not None:
            self._thread = threading.Thread(target=self._run, name="sfm-stop", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
