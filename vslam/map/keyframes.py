"""Keyframes of the persistent map: plain arrays with ids, no GTSAM types."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam.types import FloatArray

__all__ = ["MapKeyframe"]


@dataclass
class MapKeyframe:
    """One keyframe: its pose, what it observed and how those points looked.

    Attributes:
        id: frame index of the keyframe (never reused).
        timestamp: seconds.
        world_from_cam: (4, 4) float64 latest estimate of the left camera's pose, metres.
        landmark_ids: (N,) int64 observed landmarks (stereo and monocular observations).
        measurements: (N, 3) float64 (uL, uR, v) pixels; uR is NaN for a monocular observation.
        descriptors: (N, 32) uint8 upright ORB descriptor of each observation in the left image.
    """

    id: int
    timestamp: float
    world_from_cam: FloatArray
    landmark_ids: NDArray[np.int64]
    measurements: FloatArray
    descriptors: NDArray[np.uint8]

    def __post_init__(self) -> None:
        n = self.landmark_ids.shape[0]
        if self.measurements.shape != (n, 3) or self.descriptors.shape[0] != n:
            raise ValueError(
                f"keyframe {self.id}: {n} landmark ids, measurements {self.measurements.shape}, "
                f"descriptors {self.descriptors.shape}"
            )

    @property
    def num_observations(self) -> int:
        return int(self.landmark_ids.shape[0])

    @property
    def stereo_mask(self) -> NDArray[np.bool_]:
        """(N,) observations with a right-image match."""
        return np.isfinite(self.measurements[:, 1])

    def drop_landmarks(self, ids: NDArray[np.int64]) -> None:
        """Forget the observations of landmarks `ids` (L,) (culled from the map)."""
        keep = ~np.isin(self.landmark_ids, ids)
        if not keep.all():
            self.landmark_ids = self.landmark_ids[keep]
            self.measurements = self.measurements[keep]
            self.descriptors = self.descriptors[keep]

    def replace_landmark(self, old: int, new: int) -> None:
        """Re-label an observation of landmark `old` as `new` (loop fusion)."""
        self.landmark_ids[self.landmark_ids == old] = new
