"""What the stereo front end reports for one frame: `FrameResult` and its `Status`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from vslam.frontend.mover_tracks import MovingObject
from vslam.geometry.se3 import invert_se3
from vslam.types import FloatArray

__all__ = ["FrameResult", "Status"]

Status = Literal[
    "not_initialized", "initialized", "tracking", "lost", "reinitialized", "relocalized"
]


def _ids(n: int = 0) -> NDArray[np.int64]:
    return np.zeros(n, np.int64)


def _desc() -> NDArray[np.uint8]:
    return np.zeros((0, 32), np.uint8)


@dataclass(frozen=True)
class FrameResult:
    """Front-end output for one frame.

    Attributes:
        index: frame index. timestamp: seconds.
        world_from_cam: (4, 4) float64 front-end pose estimate of the left camera; None while
            ``status`` is ``"not_initialized"``.
        status: ``"not_initialized"`` (no map yet: the frame could not start one, no pose),
            ``"initialized"`` (first map), ``"tracking"``, ``"lost"`` (pose = motion prior),
            ``"reinitialized"`` (new map segment placed at the predicted pose) or
            ``"relocalized"`` (localised again in the existing map after a loss).
        is_keyframe: the frame is a keyframe (observations and new landmarks are filled).
        num_tracked: landmarks KLT-tracked into this frame (before RANSAC).
        num_inliers: pose inliers (landmarks kept).
        timings_ms: per-stage wall time, ms: ``detect``, ``stereo``, ``track``, ``ransac``,
            ``total``.
        observation_ids: (K,) int64 landmark ids with a stereo measurement in this keyframe
            (tracked inliers with a valid right match, then the new landmarks).
        observations: (K, 3) float64 (uL, uR, v) px, rows matching ``observation_ids``.
        observation_descriptors: (K, 32) uint8 upright ORB descriptors of those observations.
        mono_ids: (J,) int64 tracked inliers of this keyframe without a valid right match.
        mono_uv: (J, 2) float64 their left-image (u, v) px.
        mono_descriptors: (J, 32) uint8 their descriptors.
        new_landmark_ids: (M,) int64 landmarks created at this keyframe (unique, increasing,
            never reused; a subset of ``observation_ids``).
        new_landmark_positions: (M, 3) float64 their world positions, metres.
        keyframe_reason: trigger of the keyframe decision (``""`` for non-keyframes).
        keyframe_deferred: the motion trigger put off because mapping was busy (back-pressure,
            see `KeyframePolicy.decide`); ``""`` when none was.
        previous_keyframe_index: for keyframes, the frame index of the previous keyframe (-1 for
            the first keyframe and for non-keyframes).
        previous_keyframe_from_cam: for keyframes after the first, the (4, 4) front-end relative
            pose from the previous keyframe (odometry; across a tracking loss it is the motion
            prior that joins the new map segment); None otherwise.
        segment: map segment counter, incremented at every re-initialisation.
        num_landmarks: active landmarks after this frame.
        num_refound: landmarks of the local map found again at this keyframe (observed under
            their old ids, not new).
        disparity_offset: px added to every raw disparity of this frame's stereo measurements
            (the front end's estimate of the rig's rectification error when it measured them).
        moving_objects: the independently moving objects tracked in this frame (their points
            are kept out of the map and the back end).
    """

    index: int
    timestamp: float
    world_from_cam: FloatArray | None
    status: Status
    is_keyframe: bool
    num_tracked: int
    num_inliers: int
    timings_ms: dict[str, float]
    observation_ids: NDArray[np.int64] = field(default_factory=_ids)
    observations: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    mono_ids: NDArray[np.int64] = field(default_factory=_ids)
    mono_uv: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    observation_descriptors: NDArray[np.uint8] = field(default_factory=lambda: _desc())
    mono_descriptors: NDArray[np.uint8] = field(default_factory=lambda: _desc())
    new_landmark_ids: NDArray[np.int64] = field(default_factory=_ids)
    new_landmark_positions: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    keyframe_reason: str = ""
    keyframe_deferred: str = ""
    previous_keyframe_index: int = -1
    previous_keyframe_from_cam: FloatArray | None = None
    segment: int = 0
    num_landmarks: int = 0
    num_refound: int = 0
    disparity_offset: float = 0.0
    moving_objects: tuple[MovingObject, ...] = ()

    @property
    def cam_from_world(self) -> FloatArray | None:
        """(4, 4) inverse of ``world_from_cam`` (None without a pose)."""
        return None if self.world_from_cam is None else invert_se3(self.world_from_cam)
