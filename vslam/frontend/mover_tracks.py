"""What the moving-object detector (`vslam.frontend.movers`) reports and keeps per object.

`MovingObject` is one object in one frame as the front end reports it (world frame, metres);
`MoverUpdate` is one frame's detection as the tracker receives it; `MoverTrack` and
`MoverPoints` are the detector's own state: its tracks and the points it follows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vslam.types import FloatArray

__all__ = ["MoverPoints", "MoverTrack", "MoverUpdate", "MovingObject"]


@dataclass(frozen=True)
class MovingObject:
    """One independently moving rigid object in one frame.

    Attributes:
        object_id: id of the object's track, stable over frames and never reused in a run.
        centroid: (3,) float64 centroid of its points in the world frame, metres.
        extent: (3,) float64 size of the axis-aligned box of its points in the world frame
            (x, y, z; from the 5th to the 95th percentile of each), metres.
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


@dataclass
class MoverTrack:
    """A tracked object: `motion` (4, 4) moves world points from one frame to the next."""

    object_id: int
    first_frame: int
    motion: FloatArray
    velocity: FloatArray
    centroid: FloatArray
    lo: FloatArray  # (3,) world AABB corners of its last points
    hi: FloatArray
    last_time: float
    hits: int = 0
    missed: int = 0


@dataclass
class MoverPoints:
    """The detector's own points: pixel in the last image, stereo measurement and camera-frame
    position there, and the object each belongs to."""

    px: NDArray[np.float32]  # (M, 2)
    meas: FloatArray  # (M, 3) (uL, uR, v)
    cam: FloatArray  # (M, 3) metres, camera frame of the last image
    obj: NDArray[np.int64]  # (M,)

    @classmethod
    def empty(cls) -> MoverPoints:
        return cls(
            np.zeros((0, 2), np.float32), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
        )


@dataclass(frozen=True)
class MoverUpdate:
    """What one frame's detection gives the tracker.

    Attributes:
        objects: the reported objects (tracks with at least `min_hits` frames of support).
        candidate_is_mover: (N,) bool per candidate passed in, True if it joined an object.
    """

    objects: tuple[MovingObject, ...]
    candidate_is_mover: NDArray[np.bool_]
