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
    """

    is_keyframe: bool
    reason: str = ""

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
    """

    min_tracked_ratio: float = 0.6
    min_tracked: int = 150
    max_translation: float = 3.0
    max_rotation_deg: float = 10.0
    max_gap: int = 10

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
    ) -> KeyframeDecision:
        """Keyframe decision for the current frame.

        Args:
            num_tracked: landmarks tracked (pose inliers) in the current frame.
            num_at_keyframe: landmarks the last keyframe had after its update (> 0).
            keyframe_from_cam: (4, 4) current camera in the last keyframe's frame.
            frames_since_keyframe: current frame index - last keyframe's index (>= 1).
        Returns:
            :class:`KeyframeDecision`.
        """
        if num_at_keyframe > 0 and num_tracked < self.min_tracked_ratio * num_at_keyframe:
            return KeyframeDecision(True, "tracked_ratio")
        if num_tracked < self.min_tracked:
            return KeyframeDecision(True, "min_tracked")
        T = np.asarray(keyframe_from_cam, dtype=np.float64)
        if float(np.linalg.norm(T[:3, 3])) > self.max_translation:
            return KeyframeDecision(True, "translation")
        if np.degrees(rotation_angle(T[:3, :3])) > self.max_rotation_deg:
            return KeyframeDecision(True, "rotation")
        if frames_since_keyframe >= self.max_gap:
            return KeyframeDecision(True, "max_gap")
        return KeyframeDecision(False, "")
