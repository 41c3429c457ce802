"""The online pipeline: front end, keyframes, iSAM2 back end, map, events."""

from vslam.pipeline.events import (
    BackendRestarted,
    Event,
    EventBus,
    FrameTracked,
    KeyframeAdded,
    LoopClosed,
    MapUpdated,
    MovingObjects,
    RelocalizationFailed,
    Relocalized,
    TrackingLost,
)
from vslam.pipeline.pipeline import (
    NoMapError,
    Pipeline,
    PipelineConfig,
    PipelineResult,
    run_sequence,
)

__all__ = [
    "BackendRestarted",
    "Event",
    "EventBus",
    "FrameTracked",
    "KeyframeAdded",
    "LoopClosed",
    "MapUpdated",
    "MovingObjects",
    "NoMapError",
    "Pipeline",
    "PipelineConfig",
    "PipelineResult",
    "RelocalizationFailed",
    "Relocalized",
    "TrackingLost",
    "run_sequence",
]
