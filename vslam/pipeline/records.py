"""What a run reports about loop closure, relocalisation and moving objects, collected from
its events.

`RunRecorder` subscribes to a pipeline and keeps the `LoopClosed`, `Relocalized`,
`RelocalizationFailed` and `TrackingLost` events and the records of the `MovingObjects` ones.
`summary.json` (`vslam.outputs`), the service's jobs and its live sessions all build their loop,
relocalisation and moving-object records through it and the `*_record` functions here and in
`vslam.pipeline.movers`, so the command line and the service report the same fields.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from vslam.pipeline.events import (
    Event,
    FrameTracked,
    LoopClosed,
    MovingObjects,
    RelocalizationFailed,
    Relocalized,
    TrackingLost,
)
from vslam.pipeline.movers import moving_objects_record, moving_objects_summary


def loop_record(event: LoopClosed) -> dict[str, Any]:
    """JSON-ready fields of a loop closure, without its poses.

    Keys: query_frame, match_frame (frame indices), inliers, fused, correction_m (metres),
    correction_deg (degrees), keyframes_moved, update_ms (milliseconds), method.
    """
    return {
        "query_frame": int(event.query_index),
        "match_frame": int(event.match_index),
        "inliers": int(event.num_inliers),
        "fused": int(event.num_fused),
        "correction_m": round(float(event.correction_m), 6),
        "correction_deg": round(float(event.correction_deg), 6),
        "keyframes_moved": len(event.keyframe_poses),
        "update_ms": round(float(event.update_ms), 3),
        "method": str(event.method),
    }


def relocalized_record(event: Relocalized) -> dict[str, Any]:
    """JSON-ready fields of a relocalisation, without its pose.

    Keys: frame, match_frame (frame indices), inliers, attempts.
    """
    return {
        "frame": int(event.index),
        "match_frame": int(event.match_index),
        "inliers": int(event.num_inliers),
        "attempts": int(event.attempts),
    }


@dataclass
class RunRecorder:
    """Pipeline subscriber keeping the loop closures, the relocalisation history and the moving
    objects of a run.

    Use: `pipeline.subscribe(recorder)` (it is callable), then `recorder.summary()`.
    `moving_objects` holds one `moving_objects_record` (bounded points) per `MovingObjects`.
    """

    loops: list[LoopClosed] = field(default_factory=list)
    relocalized: list[Relocalized] = field(default_factory=list)
    failed: list[RelocalizationFailed] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)
    last_status: str | None = None
    moving_objects: list[dict[str, Any]] = field(default_factory=list)

    def __call__(self, event: Event) -> None:
        if isinstance(event, FrameTracked):
            self.last_status = event.status
        elif isinstance(event, LoopClosed):
            self.loops.append(event)
        elif isinstance(event, Relocalized):
            self.relocalized.append(event)
        elif isinstance(event, RelocalizationFailed):
            self.failed.append(event)
        elif isinstance(event, TrackingLost):
            self.lost.append(int(event.index))
        elif isinstance(event, MovingObjects):
            self.moving_objects.append(moving_objects_record(event))

    def loops_summary(self) -> list[dict[str, Any]]:
        """One `loop_record` per loop closure, in the order they were closed."""
        return [loop_record(ev) for ev in self.loops]

    def relocalization_summary(self) -> dict[str, Any]:
        """The relocalisation record of the run.

        Keys:
            attempts: frames on which relocalisation was tried (successes + failures).
            successes: one `relocalized_record` per relocalised frame, in frame order.
            failures: frames on which it failed. failure_reasons: {reason: count}.
            stayed_lost: frame indices that never got a pose in the map (lost, or failed to
                relocalise), ascending.
            lost_at_end: the last frame's tracking status was "lost".
        """
        relocated = {int(ev.index) for ev in self.relocalized}
        lost = set(self.lost) | {int(ev.index) for ev in self.failed}
        return {
            "attempts": len(self.relocalized) + len(self.failed),
            "successes": [
                relocalized_record(ev) for ev in sorted(self.relocalized, key=lambda e: e.index)
            ],
            "failures": len(self.failed),
            "failure_reasons": dict(Counter(ev.reason for ev in self.failed)),
            "stayed_lost": sorted(lost - relocated),
            "lost_at_end": self.last_status == "lost",
        }

    def summary(self) -> dict[str, Any]:
        """{"loops": `loops_summary()`, "relocalization": `relocalization_summary()`,
        "moving_objects": `moving_objects_summary` of the recorded frames}."""
        return {
            "loops": self.loops_summary(),
            "relocalization": self.relocalization_summary(),
            "moving_objects": moving_objects_summary(self.moving_objects),
        }
