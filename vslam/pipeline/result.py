"""What a pipeline run produced: `PipelineResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from vslam.geometry.camera import StereoCamera
from vslam.map import SlamMap
from vslam.types import FloatArray

if TYPE_CHECKING:
    from vslam.pipeline.config import PipelineConfig

__all__ = ["PipelineResult"]


@dataclass
class PipelineResult:
    """Everything a run produced.

    The N rows are the frames with a pose: every processed frame from the one that started the
    map on. Frames before it could not start a map and have no pose; they are only listed in
    `uninitialized_frames`.

    Attributes:
        camera: the stereo calibration used.
        timestamps: (N,) seconds of every frame with a pose.
        world_from_cam: (N, 4, 4) final pose of those frames (keyframes optimised, the others
            attached to their keyframe).
        keyframe_indices: (K,) rows (into the per-frame arrays) of the keyframes.
        landmark_ids: (L,) int64; landmarks: (L, 3) float64 metres, world frame.
        landmark_colors: (L,) uint8 grey level of each landmark in the image it was created in.
        statuses: per-frame tracking status.
        lost_frames: indices of frames where tracking was lost.
        timings_ms: mean per-stage milliseconds per frame.
        fps: the run rate: frames per second over the wall time until the map is final
            (decoding and the back end's last updates included when run() read the images).
        tracking_fps: the tracking rate: frames per second over the time until the last frame
            had its pose (the map may still be revised after that); 0.0 when unknown.
        complete: False if the run was stopped before the end of the sequence.
        frame_indices: (N,) int64 frame index (`StereoFrame.index`) of every row; empty when
            built without it, then filled with 0..N-1.
        uninitialized_frames: indices of the frames before the map started (no pose).
        slam_map: the persistent map (keyframes with descriptors, landmarks, covisibility) with
            the final poses and positions, for saving and reuse; None when not kept.
        stereo_calibration: the front end's disparity-offset estimate at the end of the run
            (`DisparityOffsetEstimator.record`).
        realtime: the back-end mode, per-frame latency, back-end lag and update costs
            (`RealtimeStats.record`).
        config: the PipelineConfig of the run (what `write_outputs` stores in map.npz).
        keyframe_covariances: {frame index: (6, 6)} the back end's marginal covariance of
            each keyframe at the end (GTSAM's Pose3 tangent: rx, ry, rz in rad, tx, ty, tz
            in m, in the camera frame); keyframes without one (no back end, out of a
            fixed-lag window, undetermined) are left out.
    """

    camera: StereoCamera
    timestamps: FloatArray
    world_from_cam: FloatArray
    keyframe_indices: NDArray[np.int64]
    landmark_ids: NDArray[np.int64]
    landmarks: FloatArray
    landmark_colors: NDArray[np.uint8]
    statuses: list[str]
    lost_frames: list[int]
    timings_ms: dict[str, float]
    fps: float
    complete: bool = True
    tracking_fps: float = 0.0
    keyframe_observations: dict[int, tuple[NDArray[np.int64], FloatArray]] = field(
        default_factory=dict, repr=False
    )
    frame_indices: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    uninitialized_frames: list[int] = field(default_factory=list)
    slam_map: SlamMap | None = field(default=None, repr=False)
    stereo_calibration: dict[str, Any] = field(default_factory=dict)
    realtime: dict[str, Any] = field(default_factory=dict)
    config: PipelineConfig | None = field(default=None, repr=False)
    keyframe_covariances: dict[int, FloatArray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        n = len(self.timestamps)
        if len(self.frame_indices) == 0 and n:
            self.frame_indices = np.arange(n, dtype=np.int64)
        if len(self.frame_indices) != n:
            raise ValueError(f"{len(self.frame_indices)} frame indices for {n} frames")

    @property
    def keyframe_poses(self) -> FloatArray:
        """(K, 4, 4) world_from_cam of the keyframes."""
        return self.world_from_cam[self.keyframe_indices]
