"""Stereo frames and the sequence protocol every dataset reader implements."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from vslam.geometry.camera import StereoCamera
from vslam.types import FloatArray


@dataclass(frozen=True)
class StereoFrame:
    """One rectified stereo pair.

    Attributes:
        index: 0-based frame index within its sequence.
        timestamp: seconds.
        left, right: (H, W) uint8 grayscale, rectified (rows are epipolar lines).
    """

    index: int
    timestamp: float
    left: NDArray[np.uint8]
    right: NDArray[np.uint8]

    def __post_init__(self) -> None:
        for name in ("left", "right"):
            img = getattr(self, name)
            if not isinstance(img, np.ndarray) or img.ndim != 2 or img.dtype != np.uint8:
                raise ValueError(
                    f"frame {self.index}: {name} image must be a (H, W) uint8 array, "
                    f"got {getattr(img, 'shape', None)} {getattr(img, 'dtype', type(img))}"
                )
        if self.left.shape != self.right.shape:
            raise ValueError(
                f"frame {self.index}: left {self.left.shape} and right {self.right.shape} "
                "sizes differ"
            )


@runtime_checkable
class StereoSequence(Protocol):
    """A finite rectified stereo sequence.

    Attributes:
        name: human-readable name.
        camera: rectified stereo calibration (image width/height set).
        timestamps: (N,) float64 seconds.
        groundtruth: (N, 4, 4) float64 world_from_cam0 per frame, or None.
    """

    name: str
    camera: StereoCamera
    timestamps: FloatArray
    groundtruth: FloatArray | None

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[StereoFrame]: ...

    def frame(self, index: int) -> StereoFrame: ...
