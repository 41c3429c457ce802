"""Binary descriptors (upright ORB) at given keypoints, and Hamming distances between them.

The front end tracks with KLT, which needs no descriptor; descriptors are computed only where
the map needs them (keyframe observations, local-map search, place recognition, relocalisation).
Keypoints keep angle 0 (upright: a road camera hardly rolls, and upright BRIEF is the more
discriminative there) and octave 0. The image is padded by reflection so that a keypoint near the
border still gets a descriptor (ORB would otherwise drop it), one per input row, always.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["DESCRIPTOR_BYTES", "OrbDescriber", "hamming"]

#: Bytes per ORB descriptor (256 bits).
DESCRIPTOR_BYTES = 32
_PATCH = 31
_PAD = _PATCH // 2 + 2

# popcount of every byte value, for Hamming distances in numpy.
_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


class OrbDescriber:
    """Upright ORB descriptors of keypoints in a grey image (OpenCV's ORB, one pyramid level)."""

    def __init__(self) -> None:
        self._orb = cv2.ORB_create(nfeatures=1, nlevels=1, edgeThreshold=_PAD, patchSize=_PATCH)

    def compute(self, image: NDArray[np.uint8], px: np.ndarray) -> NDArray[np.uint8]:
        """(N, 32) uint8 descriptors of the (N, 2) pixel positions (u, v) in `image` (H, W)."""
        px = np.asarray(px, dtype=np.float32).reshape(-1, 2)
        n = px.shape[0]
        out = np.zeros((n, DESCRIPTOR_BYTES), np.uint8)
        if n == 0:
            return out
        padded = cv2.copyMakeBorder(image, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REFLECT_101)
        h, w = image.shape
        u = np.clip(px[:, 0], 0, w - 1) + _PAD
        v = np.clip(px[:, 1], 0, h - 1) + _PAD
        kps = [
            cv2.KeyPoint(float(a), float(b), float(_PATCH), 0.0, 0.0, 0, i)
            for i, (a, b) in enumerate(zip(u.tolist(), v.tolist(), strict=True))
        ]
        kept, desc = self._orb.compute(padded, kps)
        if desc is not None and len(kept):
            rows = np.fromiter((k.class_id for k in kept), np.int64, count=len(kept))
            out[rows] = desc
        return out


def hamming(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.int64]:
    """Hamming distances (bits) between rows of `a` and `b`, (N, 32) uint8 or broadcastable."""
    return _POPCOUNT[np.bitwise_xor(a, b)].sum(axis=-1, dtype=np.int64)
