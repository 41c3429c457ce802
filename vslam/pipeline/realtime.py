"""What a run says about real time: per-frame latency, back-end lag and back-end update costs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vslam.pipeline.messages import MapState

__all__ = ["RealtimeStats", "percentiles"]


def percentiles(values: list[float] | np.ndarray) -> dict[str, float]:
    """{"mean", "p50", "p95", "max"} of `values` (all 0.0 when empty), rounded to 0.001."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return {"mean": 0.0, "p50": 0.0, "p95": 0.0, "max": 0.0}
    return {
        "mean": round(float(arr.mean()), 3),
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p95": round(float(np.percentile(arr, 95)), 3),
        "max": round(float(arr.max()), 3),
    }


@dataclass
class RealtimeStats:
    """Collected by the pipeline frame by frame.

    Attributes:
        mode: "sync" (each keyframe mapped before the next frame) or "parallel" (the back end in
            its own process).
        latency_ms: wall time of every frame's `Pipeline.process`, milliseconds.
        waiting: keyframes sent to the back end and not yet revised, after every frame.
        deferred: {motion trigger: frames} whose keyframe waited because the back end was busy
            (`PipelineConfig.max_backend_lag`).
    """

    mode: str
    latency_ms: list[float] = field(default_factory=list)
    waiting: list[int] = field(default_factory=list)
    deferred: dict[str, int] = field(default_factory=dict)

    def defer(self, trigger: str) -> None:
        """Count a frame whose keyframe (asked for by `trigger`) waited for the back end."""
        self.deferred[trigger] = self.deferred.get(trigger, 0) + 1

    def frame(self, latency_ms: float, waiting: int) -> None:
        """Record one frame."""
        self.latency_ms.append(latency_ms)
        self.waiting.append(waiting)

    def record(self, state: MapState, restarts: int) -> dict[str, Any]:
        """JSON-ready record for `PipelineResult.realtime` and summary.json.

        Keys: backend_mode; latency_ms and backend_lag_keyframes ({mean, p50, p95, max});
        backend_updates (count), keyframes_per_update ({mean, max}), update_ms ({mean, p50,
        p95, max}, wall time of each back-end update in mapping); backend_restarts;
        keyframes_deferred ({"total", and frames per motion trigger}).
        """
        per_update = state.keyframes_per_update
        return {
            "backend_mode": self.mode,
            "latency_ms": percentiles(self.latency_ms),
            "backend_lag_keyframes": percentiles([float(w) for w in self.waiting]),
            "backend_updates": int(len(state.update_ms)),
            "keyframes_per_update": {
                "mean": round(float(per_update.mean()), 3) if len(per_update) else 0.0,
                "max": int(per_update.max()) if len(per_update) else 0,
            },
            "update_ms": percentiles(state.update_ms),
            "backend_restarts": int(restarts),
            "keyframes_deferred": {"total": sum(self.deferred.values()), **self.deferred},
        }
