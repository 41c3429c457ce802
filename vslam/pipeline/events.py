"""Typed pipeline events and a small synchronous event bus (one per pipeline, no globals)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vslam.frontend.mover_tracks import MovingObject
from vslam.types import FloatArray

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameTracked:
    """A frame went through the front end.

    Attributes:
        index: frame index. timestamp: seconds.
        world_from_cam: (4, 4) float64 pose of the left camera (best current estimate); None
            when status is "not_initialized" (no map yet, so no pose).
        status: "not_initialized" | "initialized" | "tracking" | "lost" | "reinitialized".
        is_keyframe: the frame became a keyframe.
        num_inliers: pose inliers.
        fps: frames per second over the run so far.
    """

    index: int
    timestamp: float
    world_from_cam: FloatArray | None
    status: str
    is_keyframe: bool
    num_inliers: int
    fps: float


@dataclass(frozen=True)
class KeyframeAdded:
    """A keyframe entered the map.

    In sync mode it comes after the back end's update, with the optimised pose and the
    measurements the back end took; in parallel mode as soon as the keyframe is sent to the back
    end, with the front end's pose and every measurement sent (revisions follow as `MapUpdated`).

    Attributes:
        index: frame index of the keyframe.
        world_from_cam: (4, 4) float64 pose (see above).
        num_observations: measurements added for it.
        new_landmark_ids: (M,) int64. new_landmark_positions: (M, 3) float64, metres, world.
    """

    index: int
    world_from_cam: FloatArray
    num_observations: int
    new_landmark_ids: NDArray[np.int64]
    new_landmark_positions: FloatArray


@dataclass(frozen=True)
class MapUpdated:
    """The back end revised the map.

    Attributes:
        keyframe_poses: {frame index: (4, 4) world_from_cam} of the revised keyframes.
        landmark_ids: (L,) int64 revised landmarks; landmark_positions: (L, 3) metres, world.
        update_ms: back-end update time, milliseconds.
    """

    keyframe_poses: dict[int, FloatArray]
    landmark_ids: NDArray[np.int64]
    landmark_positions: FloatArray
    update_ms: float


@dataclass(frozen=True)
class TrackingLost:
    """Tracking failed on a frame; the pose is the motion prior until re-initialisation."""

    index: int
    timestamp: float
    reason: str = ""


@dataclass(frozen=True)
class LoopClosed:
    """A verified loop closure entered the back end.

    The keyframe poses it moved are the back end's estimate right after the loop-closing
    update; a `MapUpdated` with the moved landmarks may follow.

    Attributes:
        query_index: frame index of the current keyframe.
        match_index: frame index of the earlier keyframe it was matched to.
        num_inliers: PnP inliers of the geometric verification.
        num_fused: landmarks fused with their earlier duplicates.
        correction_m: how far the query keyframe moved, metres.
        correction_deg: how much the query keyframe rotated, degrees.
        keyframe_poses: {frame index: (4, 4) float64 world_from_cam} of every keyframe the
            closure moved.
        update_ms: duration of the loop-closing back-end update, milliseconds.
        method: "isam2" (incremental update) or "pose_graph" (Pose3 graph optimisation).
    """

    query_index: int
    match_index: int
    num_inliers: int
    num_fused: int
    correction_m: float
    correction_deg: float
    keyframe_poses: dict[int, FloatArray]
    update_ms: float
    method: str


@dataclass(frozen=True)
class Relocalized:
    """Tracking was lost and the frame was localised again in the existing map.

    Attributes:
        index: frame index. timestamp: seconds.
        world_from_cam: (4, 4) float64 pose of the left camera found in the map.
        match_index: frame index of the keyframe it was localised against.
        num_inliers: PnP inliers of the localisation.
        attempts: frames tried since the loss (1 = the first lost frame's successor).
    """

    index: int
    timestamp: float
    world_from_cam: FloatArray
    match_index: int
    num_inliers: int
    attempts: int


@dataclass(frozen=True)
class RelocalizationFailed:
    """A lost frame could not be localised in the map yet; the next frame tries again.

    Attributes:
        index: frame index. timestamp: seconds.
        attempts: frames tried since the loss, this one included.
        reason: why it failed (e.g. no place candidate, too few PnP inliers).
    """

    index: int
    timestamp: float
    attempts: int
    reason: str


@dataclass(frozen=True)
class BackendRestarted:
    """The back-end process died and was restarted from the map (parallel mode).

    Attributes:
        index: frame index at which tracking noticed. reason: how it died (signal, exit code).
        keyframes: keyframes the new back end was seeded with.
        restarts: restarts so far in this run.
    """

    index: int
    reason: str
    keyframes: int
    restarts: int


@dataclass(frozen=True)
class MovingObjects:
    """Independently moving objects the front end tracked in a frame (their points are kept
    out of the map), or objects that left it.

    Emitted after the frame's `FrameTracked` for every frame with at least one object, and
    once more for the first frame after an object was last seen (then `ended` names it, and
    `objects` may be empty).

    Attributes:
        index: frame index. timestamp: seconds.
        objects: the objects tracked in this frame (world frame of the map, metres, m/s).
        ended: ids of the objects of the previous frame that this frame does not have, ascending:
            their track ended, or missed this frame (a track found again keeps its id).
    """

    index: int
    timestamp: float
    objects: tuple[MovingObject, ...]
    ended: tuple[int, ...] = ()


Event = (
    FrameTracked
    | KeyframeAdded
    | MapUpdated
    | TrackingLost
    | LoopClosed
    | Relocalized
    | RelocalizationFailed
    | MovingObjects
    | BackendRestarted
)
Subscriber = Callable[[Event], None]


@dataclass
class EventBus:
    """Delivers events to subscribers synchronously; a failing subscriber is logged, not fatal."""

    subscribers: list[Subscriber] = field(default_factory=list)

    def subscribe(self, callback: Subscriber) -> Callable[[], None]:
        """Register `callback`; returns a function that unsubscribes it."""
        self.subscribers.append(callback)

        def unsubscribe() -> None:
            if callback in self.subscribers:
                self.subscribers.remove(callback)

        return unsubscribe

    def emit(self, event: Event) -> None:
        for callback in list(self.subscribers):
            try:
                callback(event)
            except Exception:  # a viewer or client bug must not stop tracking
                log.exception("event subscriber %r failed on %s", callback, type(event).__name__)
