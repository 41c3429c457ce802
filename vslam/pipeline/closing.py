"""Closing a verified loop in the back end, and what it changed.

The loop's duplicate landmarks are fused with the old ones they matched and a relative-pose
factor joins the two keyframes, in one incremental iSAM2 update. When the correction is large
(`Isam2Backend.loop_needs_pose_graph`), the keyframes' Pose3 graph is optimised first and iSAM2
goes on from the bent trajectory (TORO's route). The persistent map then takes every revised
pose and position, and the fused ids.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam.backend import Isam2Backend, UpdateReport
from vslam.geometry.se3 import invert_se3, rotation_angle
from vslam.map import SlamMap
from vslam.pipeline.events import LoopClosed
from vslam.pipeline.loops import PlaceHit
from vslam.types import FloatArray

__all__ = ["LoopClosure", "close_loop"]


@dataclass(frozen=True)
class LoopClosure:
    """The result of closing one loop.

    Attributes:
        poses: {frame index: (4, 4) world_from_cam} of every keyframe after the update.
        landmark_ids: (L,) int64; landmarks: (L, 3) world metres, after the update.
        fused: landmarks fused with their earlier duplicates.
        method: "isam2" or "pose_graph".
        update_ms: wall time of the whole loop-closing step, milliseconds.
        report: the loop-closing iSAM2 update's report.
        correction_m, correction_deg: how far the query keyframe moved and turned.
    """

    poses: dict[int, FloatArray]
    landmark_ids: NDArray[np.int64]
    landmarks: FloatArray
    fused: int
    method: str
    update_ms: float
    report: UpdateReport
    correction_m: float
    correction_deg: float

    def event(self, query: int, hit: PlaceHit, moved: dict[int, FloatArray]) -> LoopClosed:
        """The `LoopClosed` event for subscribers; `moved`: the keyframes whose pose changed."""
        return LoopClosed(
            query,
            hit.match,
            hit.num_inliers,
            self.fused,
            self.correction_m,
            self.correction_deg,
            moved,
            self.update_ms,
            self.method,
        )


def close_loop(
    backend: Isam2Backend, slam_map: SlamMap, hit: PlaceHit, sigmas: FloatArray
) -> LoopClosure:
    """Close the loop `hit` (query keyframe `hit.query`, earlier keyframe `hit.match`).

    Args:
        backend: the back end holding both keyframes.
        slam_map: the persistent map; its fused ids, poses and positions are updated.
        hit: the verified, consistent loop (pairs = (duplicate id, old id)).
        sigmas: (6,) rotation (rad) and translation (m) sigmas of the relative-pose factor.
    """
    query = hit.query
    before = backend.pose(query)
    t0 = time.perf_counter()
    if backend.loop_needs_pose_graph(hit.match, query, hit.match_from_query):
        method = "pose_graph"
        backend.correct_loop_with_pose_graph(hit.match, query, hit.match_from_query, sigmas)
        fused = backend.fuse_landmarks(hit.pairs)
    else:
        method = "isam2"
        fused = backend.fuse_landmarks(hit.pairs)
        backend.add_loop(hit.match, query, hit.match_from_query, sigmas)
    report = backend.update()
    update_ms = 1e3 * (time.perf_counter() - t0)
    poses = backend.poses()
    ids, pts = backend.landmarks()
    for duplicate, kept in hit.pairs.tolist():
        slam_map.fuse(duplicate, kept)
    slam_map.set_poses(poses)
    slam_map.set_landmarks(ids, pts)
    delta = invert_se3(before) @ poses[query]
    return LoopClosure(
        poses,
        ids,
        pts,
        int(fused),
        method,
        update_ms,
        report,
        float(np.linalg.norm(delta[:3, 3])),
        float(np.degrees(rotation_angle(delta[:3, :3]))),
    )
