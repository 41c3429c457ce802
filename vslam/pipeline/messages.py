"""The messages between tracking and mapping: plain arrays with ids, never library objects.

Tracking sends a :class:`KeyframeMessage` per keyframe; mapping answers with
:class:`Correction` s (a revision number plus the keyframe poses and landmark positions it
moved) and, when asked, a :class:`MapState` of the whole map. The same messages flow whether the
back end runs in the tracking process (sync mode) or in its own process (parallel mode), so both
modes run the same mapping code. Every field is a number, a string or a numpy array: they pickle
to a few tens of kilobytes per keyframe (observations, not images).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from vslam.frontend import FrameResult
from vslam.geometry.camera import StereoCamera
from vslam.types import FloatArray

if TYPE_CHECKING:
    from vslam.pipeline.config import PipelineConfig

__all__ = [
    "Correction",
    "KeyframeMessage",
    "LoopReport",
    "MapState",
    "Ready",
    "StartMessage",
    "StateRequest",
    "StopMessage",
    "WorkerFailed",
    "poses_from_arrays",
    "poses_to_arrays",
]


def _ids() -> NDArray[np.int64]:
    return np.zeros(0, np.int64)


def poses_to_arrays(poses: dict[int, FloatArray]) -> tuple[NDArray[np.int64], FloatArray]:
    """{frame index: (4, 4)} -> (ids (P,) int64, poses (P, 4, 4) float64), in key order."""
    ids = np.fromiter(poses, dtype=np.int64, count=len(poses))
    stacked = np.array([poses[k] for k in ids.tolist()], dtype=np.float64).reshape(-1, 4, 4)
    return ids, stacked


def poses_from_arrays(ids: NDArray[np.int64], poses: FloatArray) -> dict[int, FloatArray]:
    """The inverse of :func:`poses_to_arrays`."""
    return {int(k): poses[i] for i, k in enumerate(ids.tolist())}


@dataclass
class KeyframeMessage:
    """One keyframe for mapping: what the back end and the map need of a `FrameResult`.

    The field names are `FrameResult`'s, so mapping reads either. Array shapes as there:
    observations (K, 3) (uL, uR, v) px; mono_uv (J, 2) px; descriptors (K, 32) / (J, 32) uint8;
    new_landmark_positions (M, 3) world metres.

    Attributes:
        active_ids: (A,) the tracker's active landmarks, whose revised positions it wants back.
        reference: the keyframe the tracker's pose of this one is relative to (-1: none), and
        reference_world_from_cam: (4, 4) that keyframe's pose as tracking knew it. Mapping
            re-bases the pose and the new landmarks by how far it has since moved the reference,
            so a keyframe made before a correction reached tracking joins the corrected map.
    """

    index: int
    timestamp: float
    world_from_cam: FloatArray
    status: str
    observation_ids: NDArray[np.int64]
    observations: FloatArray
    observation_descriptors: NDArray[np.uint8]
    mono_ids: NDArray[np.int64]
    mono_uv: FloatArray
    mono_descriptors: NDArray[np.uint8]
    new_landmark_ids: NDArray[np.int64]
    new_landmark_positions: FloatArray
    previous_keyframe_from_cam: FloatArray | None
    disparity_offset: float
    active_ids: NDArray[np.int64]
    reference: int = -1
    reference_world_from_cam: FloatArray | None = None

    @classmethod
    def from_result(
        cls,
        result: FrameResult,
        active_ids: NDArray[np.int64],
        reference: int = -1,
        reference_world_from_cam: FloatArray | None = None,
    ) -> KeyframeMessage:
        """The message for a keyframe result (its arrays are shared, not copied)."""
        assert result.world_from_cam is not None
        return cls(
            index=result.index,
            timestamp=result.timestamp,
            world_from_cam=result.world_from_cam,
            status=result.status,
            observation_ids=result.observation_ids,
            observations=result.observations,
            observation_descriptors=result.observation_descriptors,
            mono_ids=result.mono_ids,
            mono_uv=result.mono_uv,
            mono_descriptors=result.mono_descriptors,
            new_landmark_ids=result.new_landmark_ids,
            new_landmark_positions=result.new_landmark_positions,
            previous_keyframe_from_cam=result.previous_keyframe_from_cam,
            disparity_offset=float(result.disparity_offset),
            active_ids=np.asarray(active_ids, dtype=np.int64),
            reference=reference,
            reference_world_from_cam=reference_world_from_cam,
        )


@dataclass
class LoopReport:
    """A loop that mapping closed (the fields of the `LoopClosed` event, plus the fused ids).

    Attributes:
        query, match: the two keyframes. inliers: verified matches. fused: landmarks fused.
        pairs: (F, 2) int64 rows (duplicate id, kept id) of the fused landmarks.
        correction_m, correction_deg: how far the query keyframe moved and turned.
        method: "isam2" or "pose_graph". update_ms: the loop-closing step's wall time.
    """

    query: int
    match: int
    inliers: int
    fused: int
    pairs: NDArray[np.int64]
    correction_m: float
    correction_deg: float
    method: str
    update_ms: float


@dataclass
class Correction:
    """One revision of the map by mapping: what one back-end update (or loop) moved.

    Attributes:
        revision: increasing number of this correction.
        keyframes: (Q,) keyframes this update added, in order (empty for a loop).
        accepted: (Q,) measurements the back end took for each of them.
        pose_ids: (P,) and poses: (P, 4, 4) world_from_cam of the keyframes it revised.
        landmark_ids: (L,) and landmarks: (L, 3) world metres of the landmarks it revised.
        rejected: (R,) new landmarks of these keyframes the back end refused.
        dropped: (D,) landmarks asked about that the back end no longer holds (culled).
        update_ms: wall time of the update in mapping, milliseconds.
        loop: the loop this correction closed, if any.
    """

    revision: int
    keyframes: NDArray[np.int64] = field(default_factory=_ids)
    accepted: NDArray[np.int64] = field(default_factory=_ids)
    pose_ids: NDArray[np.int64] = field(default_factory=_ids)
    poses: FloatArray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    landmark_ids: NDArray[np.int64] = field(default_factory=_ids)
    landmarks: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    rejected: NDArray[np.int64] = field(default_factory=_ids)
    dropped: NDArray[np.int64] = field(default_factory=_ids)
    update_ms: float = 0.0
    loop: LoopReport | None = None

    @property
    def pose_dict(self) -> dict[int, FloatArray]:
        """{frame index: (4, 4)} of the revised keyframes."""
        return poses_from_arrays(self.pose_ids, self.poses)


@dataclass
class MapState:
    """The whole map as mapping holds it (for the end of a run, or a snapshot).

    Attributes:
        pose_ids: (K,) and poses: (K, 4, 4) every keyframe's latest world_from_cam.
        landmark_ids: (L,) and landmarks: (L, 3) every landmark mapping holds, world metres.
        update_ms: (U,) wall time of every back-end update so far, milliseconds.
        keyframes_per_update: (U,) keyframes each of those updates added.
        pose_covariances: (K, 6, 6) each keyframe's marginal covariance (GTSAM's Pose3
            tangent: rx, ry, rz in rad, tx, ty, tz in m, camera frame), aligned with
            `pose_ids`; NaN where the back end has none (out of its window, undetermined, or
            no back end); (0, 6, 6) when not asked for.
    """

    pose_ids: NDArray[np.int64]
    poses: FloatArray
    landmark_ids: NDArray[np.int64]
    landmarks: FloatArray
    update_ms: FloatArray = field(default_factory=lambda: np.zeros(0))
    keyframes_per_update: NDArray[np.int64] = field(default_factory=_ids)
    pose_covariances: FloatArray = field(default_factory=lambda: np.zeros((0, 6, 6)))

    @property
    def pose_dict(self) -> dict[int, FloatArray]:
        """{frame index: (4, 4)} of every keyframe."""
        return poses_from_arrays(self.pose_ids, self.poses)


@dataclass
class WorkerFailed:
    """Mapping raised an exception: its type, message and traceback text."""

    kind: str
    message: str
    traceback: str


@dataclass
class StartMessage:
    """The first message to a mapping process: what to build (camera, pipeline config as its
    pickled frozen dataclass), the map to start from (`encode_slam_map` arrays, or None), and
    the disparity offset (px) a seeded map's measurements already carry."""

    camera: StereoCamera
    config: PipelineConfig
    start_map: dict[str, np.ndarray] | None
    seeded: bool
    disparity_offset: float = 0.0


@dataclass
class Ready:
    """A mapping process built its back end (and seeded it) and takes keyframes now."""

    pid: int


@dataclass
class StateRequest:
    """Ask mapping for a :class:`MapState`, after `iterations` extra back-end iterations."""

    iterations: int


@dataclass
class StopMessage:
    """Ask a mapping process to exit."""
