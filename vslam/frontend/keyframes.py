"""Keyframe selection: pure logic on tracking statistics and the motion since the last keyframe."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.frontend.config import FrontendConfig
from vslam.geometry.se3 import rotation_angle


@dataclass(frozen=True)
class KeyframeDecision:
    """Whether to make a keyframe and why.

    Attributes:
        is_keyframe: make the current frame a keyframe.
        reason: ``"tracked_ratio"``, ``"min_tracked"``, ``"translation"``, ``"rotation"``,
            ``"max_gap"`` or ``""`` when not a keyframe (first trigger that fired).
        deferred: the motion trigger that fired but was put off because mapping is busy
            (back-pressure), ``""`` otherwise.
    """

    is_keyframe: bool
    reason: str = ""
    deferred: str = ""

    def __bool__(self) -> bool:
        return self.is_keyframe


@dataclass(frozen=True)
class KeyframePolicy:
    """New keyframe when tracking thins out or the camera moved far enough from the last one.

    Attributes:
        min_tracked_ratio: tracked landmarks now / landmarks at the last keyframe below this.
        min_tracked: fewer tracked landmarks than this.
        max_translation: metres between the last keyframe and now.
        max_rotation_deg: degrees between the last keyframe and now.
        max_gap: frames since the last keyframe reaching this.
        busy_factor: while mapping is busy, the motion triggers (translation, rotation, gap)
            wait until the motion is this many times their threshold (ORB-SLAM's tracking
            likewise inserts no keyframe while local mapping is busy unless tracking thins
            out); the tracking triggers never wait.
    """

    min_tracked_ratio: float = 0.6
    min_tracked: int = 150
    max_translation: float = 3.0
    max_rotation_deg: float = 10.0
    max_gap: int = 10
    busy_factor: float = 2.0

    @classmethod
    def from_config(cls, config: FrontendConfig) -> KeyframePolicy:
        """Policy with the ``kf_*`` thresholds of a :class:`FrontendConfig`."""
        return cls(
            min_tracked_ratio=config.kf_min_tracked_ratio,
            min_tracked=config.kf_min_tracked,
            max_translation=config.kf_max_translation,
            max_rotation_deg=config.kf_max_rotation_deg,
            max_gap=config.kf_max_gap,
        )

    def decide(
        self,
        num_tracked: int,
        num_at_keyframe: int,
        keyframe_from_cam: np.ndarray,
        frames_since_keyframe: int,
        mapping_busy: bool = False,
    ) -> KeyframeDecision:
        """Keyframe decision for the current frame.

        Args:
            num_tracked: landmarks tracked (pose inliers) in the current frame.
            num_at_keyframe: landmarks the last keyframe had after its update (> 0).
            keyframe_from_cam: (4, 4) current camera in the last keyframe's frame.
            frames_since_keyframe: current frame index - last keyframe's index (>= 1).
            mapping_busy: the back end has as many keyframes waiting as it may; motion
                triggers then wait (up to `busy_factor` times their threshold).
        Returns:
            :class:`KeyframeDecision`.
        """
        if num_at_keyframe > 0 and num_tracked < self.min_tracked_ratio * num_at_keyframe:
            return KeyframeDecision(True, "tracked_ratio")
        if num_tracked < self.min_tracked:
            return KeyframeDecision(True, "min_tracked")
        T = np.asarray(keyframe_from_cam, dtype=np.float64)
        translation = float(np.linalg.norm(T[:3, 3]))
        rotation = float(np.degrees(rotation_angle(T[:3, :3])))
        # (trigger, fired, motion still below busy_factor times its threshold)
        triggers = (
            ("translation", translation > self.max_translation,
             translation < self.busy_factor * self.max_translation),
            ("rotation", rotation > self.max_rotation_deg,
             rotation < self.busy_factor * self.max_rotation_deg),
            ("max_gap", frames_since_keyframe >= self.max_gap,
             frames_since_keyframe < self.busy_factor * self.max_gap),
        )  # fmt: skip
        for reason, fired, can_wait in triggers:
            if fired:
                if mapping_busy and can_wait:
                    return KeyframeDecision(False, "", deferred=reason)
                return KeyframeDecision(True, reason)
        return KeyframeDecision(False, "")
