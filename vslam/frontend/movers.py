"""Independently moving objects seen by the front end (the ML-RANSAC idea).

`MovingObject` is what the front end reports per frame for each object it tracks: a stable id,
where the object is, how big it is and how fast it moves, all in the world frame of the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vslam.types import FloatArray

__all__ = ["MovingObject"]


@dataclass(frozen=True)
class MovingObject:
    """One independently moving rigid object in one frame.

    Attributes:
        object_id: id of the object's track, stable over frames and never reused in a run.
        centroid: (3,) float64 centroid of its points in the world frame, metres.
        extent: (3,) float64 size of the axis-aligned box of its points in the world frame
            (x, y, z), metres.
        velocity: (3,) float64 velocity of the centroid in the world frame, m/s (zeros on the
            first frame of a track).
        num_points: points that support the object's motion in this frame.
        points: (num_points, 3) float64 those points in the world frame, metres.
        pixels: (num_points, 2) float64 their left-image (u, v), pixels.
        age: frames since the track started (0 on its first frame).
    """

    object_id: int
    centroid: FloatArray
    extent: FloatArray
    velocity: FloatArray
    num_points: int
    points: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    pixels: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    age: int = 0

    def as_dict(self) -> dict[str, object]:
        """A JSON-ready summary (no per-point arrays): id, centroid, extent, velocity, counts."""
        return {
            "id": int(self.object_id),
            "centroid": [float(v) for v in self.centroid],
            "extent": [float(v) for v in self.extent],
            "velocity": [float(v) for v in self.velocity],
            "num_points": int(self.num_points),
            "age": int(self.age),
        }
