"""The persistent map: keyframes, landmarks, covisibility, as plain data (no GTSAM types).

The pipeline adds every keyframe with its observations and descriptors, writes the back end's
revised poses and positions back, and asks it for the local map (landmarks of the keyframes
covisible with a reference keyframe) and for loop-candidate neighbourhoods.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
from numpy.typing import NDArray

from vslam.map.covisibility import CovisibilityGraph
from vslam.map.keyframes import MapKeyframe
from vslam.map.landmarks import MapLandmarks, MapPoints
from vslam.types import FloatArray

__all__ = ["SlamMap"]


class SlamMap:
    """Keyframes (by frame index), landmarks (by id) and their covisibility graph."""

    def __init__(self) -> None:
        self.keyframes: dict[int, MapKeyframe] = {}
        self.landmarks = MapLandmarks()
        self.covisibility = CovisibilityGraph()

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def keyframe_ids(self) -> list[int]:
        """Keyframe ids in insertion order."""
        return self.covisibility.keyframes

    def add_keyframe(
        self,
        keyframe: MapKeyframe,
        new_landmarks: Mapping[int, np.ndarray] | None = None,
    ) -> None:
        """Insert a keyframe; `new_landmarks` gives {id: (3,) world position} of the landmarks it
        created (known landmarks it re-observed keep their positions)."""
        if keyframe.id in self.keyframes:
            raise ValueError(f"keyframe {keyframe.id} is already in the map")
        if new_landmarks:
            self.landmarks.set_positions(new_landmarks.keys(), new_landmarks.values())
        self.keyframes[keyframe.id] = keyframe
        co = self.landmarks.observe(keyframe.id, keyframe.landmark_ids, keyframe.descriptors)
        self.covisibility.add_keyframe(keyframe.id, co)

    def set_poses(self, world_from_cam: Mapping[int, np.ndarray]) -> None:
        """Write revised keyframe poses {frame index: (4, 4)} (unknown keyframes are ignored)."""
        for kf, pose in world_from_cam.items():
            if kf in self.keyframes:
                self.keyframes[kf].world_from_cam = np.asarray(pose, dtype=np.float64).copy()

    def set_landmarks(self, ids: NDArray[np.int64], positions: FloatArray) -> None:
        """Write revised positions (L, 3) of existing landmarks `ids` (L,)."""
        pairs = zip(ids.tolist(), positions, strict=True)
        known = [(i, p) for i, p in pairs if i in self.landmarks]
        if known:
            self.landmarks.set_positions([i for i, _ in known], [p for _, p in known])

    def remove_landmarks(self, ids: Iterable[int]) -> None:
        """Forget landmarks (rejected or culled by the back end), and their keyframes'
        observations of them."""
        ids = list(ids)
        by_keyframe: dict[int, list[int]] = {}
        for lid in ids:
            for kf in self.landmarks.observers.get(lid, ()):
                by_keyframe.setdefault(kf, []).append(lid)
        for kf, gone in by_keyframe.items():
            if kf in self.keyframes:
                self.keyframes[kf].drop_landmarks(np.asarray(gone, dtype=np.int64))
        self.landmarks.remove(ids)

    def fuse(self, duplicate: int, kept: int) -> None:
        """Landmark `duplicate` is `kept` seen again (a loop): its observations move to `kept`."""
        lm = self.landmarks
        if duplicate == kept or duplicate not in lm.position or kept not in lm.position:
            return
        dup_obs = lm.observers.get(duplicate, [])
        kept_obs = lm.observers.setdefault(kept, [])
        for kf in dup_obs:
            self.keyframes[kf].replace_landmark(duplicate, kept)
            if kf not in kept_obs:
                self.covisibility.add_shared(kf, kept_obs)
                kept_obs.append(kf)
        if duplicate in lm.descriptor:
            lm.descriptor[kept] = lm.descriptor[duplicate]
        lm.remove([duplicate])

    def local_keyframes(self, reference: int, limit: int = 10, min_shared: int = 10) -> list[int]:
        """`reference` and its most covisible keyframes (at most `limit` in all)."""
        if reference not in self.keyframes:
            return []
        return [reference] + self.covisibility.neighbours(reference, min_shared, limit - 1)

    def observed_by(self, keyframes: Iterable[int]) -> list[int]:
        """Ids of the landmarks the given keyframes observe (each once, in first-seen order)."""
        seen: dict[int, None] = {}
        for kf in keyframes:
            for lid in self.keyframes[kf].landmark_ids.tolist():
                seen.setdefault(lid, None)
        return list(seen)

    def points(self, ids: Iterable[int]) -> MapPoints:
        """Positions and descriptors of those landmarks (ids the map no longer has are left out)."""
        return self.landmarks.points(ids)

    def local_map(
        self, reference: int, exclude: NDArray[np.int64] | None = None, limit: int = 10
    ) -> MapPoints:
        """Landmarks of `reference`'s local keyframes, minus `exclude` (e.g. the tracked ones)."""
        ids = self.observed_by(self.local_keyframes(reference, limit))
        if exclude is not None and len(exclude):
            drop = set(np.asarray(exclude).tolist())
            ids = [i for i in ids if i not in drop]
        return self.points(ids)

    def pose(self, kf: int) -> FloatArray:
        """(4, 4) world_from_cam of keyframe `kf`."""
        return self.keyframes[kf].world_from_cam
