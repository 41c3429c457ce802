"""Landmarks of the persistent map: positions, a descriptor and the keyframes observing each."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam.types import FloatArray

__all__ = ["MapLandmarks", "MapPoints"]


@dataclass(frozen=True)
class MapPoints:
    """A selection of landmarks as arrays.

    Attributes:
        ids: (M,) int64. positions: (M, 3) float64 metres, world frame.
        descriptors: (M, 32) uint8, each landmark's most recent observation's descriptor.
    """

    ids: NDArray[np.int64]
    positions: FloatArray
    descriptors: NDArray[np.uint8]

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @classmethod
    def empty(cls) -> MapPoints:
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 32), np.uint8))


class MapLandmarks:
    """Every landmark the map holds, keyed by its id (ids are never reused)."""

    def __init__(self) -> None:
        self.position: dict[int, FloatArray] = {}
        self.descriptor: dict[int, NDArray[np.uint8]] = {}
        self.observers: dict[int, list[int]] = {}

    def __len__(self) -> int:
        return len(self.position)

    def __contains__(self, lid: int) -> bool:
        return lid in self.position

    def observe(self, kf: int, ids: NDArray[np.int64], descriptors: NDArray[np.uint8]) -> list[int]:
        """Record that keyframe `kf` observed `ids` (N,) with `descriptors` (N, 32).

        Returns, once per observed landmark, the keyframes that already observed it (the
        co-observers that covisibility counts). Ids without a position are skipped.
        """
        co: list[int] = []
        for lid, desc in zip(ids.tolist(), descriptors, strict=True):
            if lid not in self.position:
                continue
            obs = self.observers.setdefault(lid, [])
            co.extend(obs)
            if kf not in obs:
                obs.append(kf)
            self.descriptor[lid] = desc
        return co

    def set_positions(self, ids: Iterable[int], positions: Iterable[np.ndarray]) -> None:
        """Set (or add) the world positions (3,) metres of `ids`."""
        for lid, p in zip(ids, positions, strict=True):
            self.position[int(lid)] = np.asarray(p, dtype=np.float64).reshape(3)

    def remove(self, ids: Iterable[int]) -> None:
        for lid in ids:
            self.position.pop(lid, None)
            self.descriptor.pop(lid, None)
            self.observers.pop(lid, None)

    def points(self, ids: Iterable[int]) -> MapPoints:
        """The landmarks of `ids` that have a position and a descriptor, as arrays."""
        keep = [i for i in ids if i in self.position and i in self.descriptor]
        if not keep:
            return MapPoints.empty()
        return MapPoints(
            np.array(keep, dtype=np.int64),
            np.array([self.position[i] for i in keep]),
            np.array([self.descriptor[i] for i in keep], dtype=np.uint8),
        )
