"""The poses the stereo front end remembers: the last two frames (the constant-velocity motion
prior), the last keyframe and a bounded history of keyframe poses, re-based when the back end
corrects them."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from vslam.geometry.se3 import invert_se3, make_se3
from vslam.types import FloatArray

__all__ = ["PoseHistory"]


class PoseHistory:
    """world_from_cam (4, 4) poses of recent frames and keyframes.

    Args:
        max_keyframes: keyframe poses kept for corrections (the oldest are dropped).
    """

    def __init__(self, max_keyframes: int = 500) -> None:
        self.max_keyframes = max_keyframes
        self.last: FloatArray | None = None  # pose of the last frame
        self._before_last: FloatArray | None = None
        self._t_last = np.nan
        self._t_before_last = np.nan
        self.keyframe_index = -1
        self.keyframe_pose = np.eye(4)
        self._keyframes: OrderedDict[int, FloatArray] = OrderedDict()

    @property
    def has_motion(self) -> bool:
        """Two frames are known, so the prediction carries a velocity (not just the last pose)."""
        return self._before_last is not None

    def predict(self, timestamp: float) -> FloatArray:
        """Constant-velocity prediction of world_from_cam at ``timestamp`` (s).

        The last inter-frame motion is repeated, scaled by the ratio of the time steps when the
        frame rate is not constant (e.g. dropped frames).
        """
        if self.last is None:
            return np.eye(4)
        if self._before_last is None:
            return self.last.copy()
        step = invert_se3(self._before_last) @ self.last
        dt_prev = self._t_last - self._t_before_last
        dt_now = timestamp - self._t_last
        if np.isfinite(dt_prev) and np.isfinite(dt_now) and dt_prev > 0 and dt_now > 0:
            ratio = min(dt_now / dt_prev, 4.0)
            if abs(ratio - 1.0) > 1e-3:
                rotvec = Rotation.from_matrix(step[:3, :3]).as_rotvec() * ratio
                step = make_se3(Rotation.from_rotvec(rotvec).as_matrix(), step[:3, 3] * ratio)
        return self.last @ step

    def push(self, pose: FloatArray, timestamp: float) -> None:
        """Record the pose of a new frame at ``timestamp`` (s)."""
        self._before_last, self._t_before_last = self.last, self._t_last
        self.last, self._t_last = pose.copy(), float(timestamp)

    def set_keyframe(self, index: int, pose: FloatArray) -> tuple[int, FloatArray | None]:
        """Make frame ``index`` the last keyframe; returns (previous index, previous_from_cam)."""
        prev = self.keyframe_index
        odom = invert_se3(self.keyframe_pose) @ pose if prev >= 0 else None
        self.keyframe_index = index
        self.keyframe_pose = pose.copy()
        self._keyframes[index] = pose.copy()
        while len(self._keyframes) > self.max_keyframes:
            self._keyframes.popitem(last=False)
        return prev, odom

    def correct(
        self, world_from_cam_by_frame: Mapping[int, np.ndarray] | np.ndarray
    ) -> tuple[FloatArray | None, int | None]:
        """Apply corrected keyframe poses and re-base everything after the latest of them.

        The most recent corrected keyframe ``ref`` defines ``delta = new @ old^-1``; later
        keyframes and the last two frame poses are moved by it.

        Args:
            world_from_cam_by_frame: {frame index: (4, 4)} for keyframes (unknown indices are
                ignored), or a single (4, 4) pose of the last keyframe.
        Returns:
            (delta (4, 4), ref), or (None, None) when no known keyframe was given.
        """
        if isinstance(world_from_cam_by_frame, np.ndarray):
            poses = {self.keyframe_index: world_from_cam_by_frame}
        else:
            poses = dict(world_from_cam_by_frame)
        known = [int(f) for f in poses if int(f) in self._keyframes]
        if not known:
            return None, None
        ref = max(known)
        new = np.asarray(poses[ref], dtype=np.float64).reshape(4, 4)
        delta = new @ invert_se3(self._keyframes[ref])
        for f in list(self._keyframes):
            if f in poses:
                self._keyframes[f] = np.asarray(poses[f], dtype=np.float64).reshape(4, 4)
            elif f > ref:
                self._keyframes[f] = delta @ self._keyframes[f]
        if self.keyframe_index in self._keyframes:
            self.keyframe_pose = self._keyframes[self.keyframe_index].copy()
        if self.last is not None:
            self.last = delta @ self.last
        if self._before_last is not None:
            self._before_last = delta @ self._before_last
        return delta, ref
