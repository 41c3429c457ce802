"""Landmark fusion: a loop's re-observed landmarks merged with their duplicates, incrementally.

When a front end comes back to a place it gives the landmarks it sees there new ids; a verified
loop says which of them duplicate which earlier landmark. `Fusion` moves each duplicate's
measurements onto the landmark it duplicates (new factors on the kept variable, the old ones
removed by slot at the same iSAM2 update) and remembers the pair, so that a later sighting of
the duplicate id goes to the kept landmark. Nothing is re-solved in batch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numpy as np
from numpy.typing import NDArray

from vslam.backend.graph import MAX_LANDMARK_ID, MEASUREMENT_FACTORS, keyframe_of
from vslam.types import FloatArray

if TYPE_CHECKING:
    from vslam.backend.isam2 import Isam2Backend

log = logging.getLogger(__name__)


def checked_pairs(pairs: np.ndarray) -> NDArray[np.int64]:
    """The (P, 2) int64 (duplicate_id, kept_id) rows of `pairs`.

    Raises:
        ValueError: not (P, 2) integers, an id outside [0, 2**56), or a row fusing an id into
            itself.
    """
    arr = np.asarray(pairs)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"pairs must be (P, 2) (duplicate_id, kept_id), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"pairs must hold integer landmark ids, got dtype {arr.dtype}")
    out = arr.astype(np.int64)
    if out.min() < 0 or out.max() >= MAX_LANDMARK_ID:
        raise ValueError(f"landmark ids must be in [0, 2**56), got {out.min()}..{out.max()}")
    same = np.flatnonzero(out[:, 0] == out[:, 1])
    if same.size:
        row = int(same[0])
        raise ValueError(f"pairs row {row} fuses landmark {int(out[row, 0])} into itself")
    return out


class Aliases:
    """Duplicate landmark id -> the id it was fused into (chains resolved to their end)."""

    def __init__(self) -> None:
        self._to: dict[int, int] = {}

    def __len__(self) -> int:
        return len(self._to)

    def resolve(self, lid: int) -> int:
        """The id that `lid` now stands for (itself if it was never fused)."""
        root = lid
        while root in self._to:
            root = self._to[root]
        while lid != root:  # path compression
            self._to[lid], lid = root, self._to[lid]
        return root

    def add(self, duplicate: int, kept: int) -> int | None:
        """Record `duplicate` -> `kept`; returns the id it resolves to, or None when the pair is
        void (both already stand for the same landmark, e.g. the reverse of an earlier pair)."""
        dup, root = self.resolve(duplicate), self.resolve(kept)
        if dup == root:
            return None
        self._to[dup] = root
        return root

    def map_ids(self, ids: NDArray[np.int64]) -> NDArray[np.int64]:
        """(K,) ids with every fused id replaced by the one it stands for."""
        if not self._to or not len(ids):
            return ids
        return np.fromiter((self.resolve(i) for i in ids.tolist()), np.int64, len(ids))


def without_repeats(
    ids: NDArray[np.int64], meas: FloatArray, taken: set[int] | None = None
) -> FloatArray:
    """`meas` (K, D) with NaN rows where `ids` (K,) repeats an earlier id (or one in `taken`):
    after aliasing, one keyframe may name a landmark twice; the first sighting is kept and the
    others are gated as non-finite."""
    seen = set(taken or ())
    repeat = np.zeros(len(ids), dtype=bool)
    for i, lid in enumerate(ids.tolist()):
        repeat[i] = lid in seen
        seen.add(lid)
    if not repeat.any():
        return meas
    out = np.array(meas, dtype=np.float64, copy=True)
    out[repeat] = np.nan
    return out


@dataclass
class FusionResult:
    """What fusing the pending pairs did at one update.

    Attributes:
        fused: duplicates whose measurements moved to their kept landmark.
        moved: measurements re-expressed on kept landmarks.
        conflicts: measurements dropped because the kept landmark already had one from the same
            keyframe.
        alias_only: pairs whose duplicate was not in the graph (only later sightings map).
    """

    fused: int = 0
    moved: int = 0
    conflicts: int = 0
    alias_only: int = 0


class Fusion:
    """Pending landmark fusions and the alias table of one back end (full smoothing only)."""

    def __init__(self, backend: Isam2Backend):
        self._backend = backend
        self.aliases = Aliases()
        self._pending: set[int] = set()  # duplicate ids to fuse at the next update

    @property
    def pending(self) -> int:
        return len(self._pending)

    def add(self, pairs: np.ndarray) -> int:
        """Record (P, 2) (duplicate_id, kept_id) pairs for the next update; returns how many are
        not void (see `Aliases.add`)."""
        rows = checked_pairs(pairs)
        if self._backend.fixed_lag:
            raise ValueError(
                "fuse_landmarks is not supported in fixed-lag mode: a kept landmark may have "
                "been marginalised out of the window, and a marginal cannot take new factors; "
                "use full smoothing (fixed_lag=None) for loop closure"
            )
        added = 0
        for dup, kept in rows.tolist():
            if self.aliases.add(dup, kept) is None:
                log.debug("fusion %d -> %d is void: they already stand for one landmark", dup, kept)
                continue
            self._pending.add(dup)
            added += 1
        return added

    def apply(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        new_landmarks: dict[int, FloatArray],
        covisible: set[int],
    ) -> tuple[gtsam.NonlinearFactorGraph, FusionResult]:
        """Fuse the pending duplicates into the update being prepared.

        `graph`, `values` and `new_landmarks` are the staged update (values and new landmarks
        are edited in place); the returned graph replaces `graph`. Each duplicate's measurements
        in the solver are scheduled for removal (by slot, at this update's solve) and
        re-expressed, with its staged ones, on the kept landmark's variable, which is created
        at the duplicate's position when the kept id is not in the graph yet. A measurement from
        a keyframe that already measures the kept landmark is dropped. The keyframes of both
        landmarks join `covisible` (iSAM2's ordering puts them last).
        """
        result = FusionResult()
        if not self._pending:
            return graph, result
        backend = self._backend
        book, solver, make = backend.lm_book, backend.solver, backend.factors
        slots_graph = solver.factor_slots()
        staged_on: dict[int, list[int]] = {}  # point key -> indices into `graph`
        for i in range(graph.size()):
            for key in graph.at(i).keys():
                staged_on.setdefault(key, []).append(i)
        dropped_staged: set[int] = set()
        out = gtsam.NonlinearFactorGraph()
        added: list[gtsam.NonlinearFactor] = []
        added_on: dict[int, set[int]] = {}  # kept point key -> pose keys of its added factors
        for dup in sorted(self._pending):
            kept = self.aliases.resolve(dup)
            dkey = book.key(dup)
            in_solver = dup in book.in_graph and solver.exists(dkey)
            factors: list[gtsam.NonlinearFactor] = []
            waiting = book.sightings.get(dup)
            at = backend.known_position(dup) if waiting is not None else None
            if in_solver:
                position = solver.point(dkey)
            elif values.exists(dkey):
                position = np.asarray(values.atPoint3(dkey))
            elif waiting is not None and at is not None:
                # Seen once and waiting for a second keyframe: the kept landmark is that
                # second sighting, so its first one goes onto the kept variable.
                position = at
                factors.append(make.stereo(waiting.kf_id, dkey, waiting.measurement))
                del book.sightings[dup]
            else:
                result.alias_only += 1
                continue
            if in_solver:
                slots = [s for s in solver.slots_of(dkey) if slots_graph.exists(s)]
                factors.extend(slots_graph.at(s) for s in slots)
                backend.culler.removals.extend(slots)
            for i in staged_on.get(dkey, []):
                if i not in dropped_staged:
                    factors.append(graph.at(i))
                    dropped_staged.add(i)
            if values.exists(dkey):
                values.erase(dkey)
            new_landmarks.pop(dup, None)
            kkey, observers = self._kept_variable(kept, position, values, new_landmarks)
            for f in staged_on.get(kkey, []):
                observers.add(graph.at(f).keys()[0])
            observers |= added_on.setdefault(kkey, set())
            for f in factors:
                if not isinstance(f, MEASUREMENT_FACTORS):
                    continue  # a weak prior of a rebuild: the kept landmark needs none
                pose_key = f.keys()[0]
                kf = keyframe_of(pose_key)
                if pose_key in observers:
                    result.conflicts += 1
                    continue
                observers.add(pose_key)
                added_on[kkey].add(pose_key)
                stereo = isinstance(f, gtsam.GenericStereoFactor3D)
                if stereo:
                    z = f.measured()
                    added.append(make.stereo(kf, kkey, np.array([z.uL(), z.uR(), z.v()])))
                    book.stereo_count[kept] = book.stereo_count.get(kept, 0) + 1
                else:
                    added.append(make.mono(kf, kkey, np.asarray(f.measured())))
                    book.mono_count[kept] = book.mono_count.get(kept, 0) + 1
                seen = book.observers.setdefault(kept, [])
                if kf not in seen:
                    seen.append(kf)
                result.moved += 1
            covisible.update(book.observers.get(kept, []))
            track = book.mono_tracks.pop(dup, None)
            if track is not None and kept not in book.in_graph and kept not in new_landmarks:
                book.mono_tracks.setdefault(kept, track)
            book.retire(dup)
            result.fused += 1
        self._pending.clear()
        for i in range(graph.size()):
            if i not in dropped_staged:
                out.push_back(graph.at(i))
        for f in added:
            out.add(f)
        if result.fused:
            log.info(
                "fused %d landmarks: %d measurements moved, %d dropped (same keyframe)",
                result.fused,
                result.moved,
                result.conflicts,
            )
        return out, result

    def _kept_variable(
        self,
        kept: int,
        position: FloatArray,
        values: gtsam.Values,
        new_landmarks: dict[int, FloatArray],
    ) -> tuple[int, set[int]]:
        """The kept landmark's variable key, created at `position` (3,) if it has none, and the
        pose keys that already measure it in the solver."""
        backend = self._backend
        book, solver = backend.lm_book, backend.solver
        key = book.key(kept)
        if kept in book.in_graph and solver.exists(key):
            graph = solver.factor_slots()
            observers = {
                graph.at(s).keys()[0]
                for s in solver.slots_of(key)
                if graph.exists(s) and isinstance(graph.at(s), MEASUREMENT_FACTORS)
            }
            return key, observers
        if kept in new_landmarks or values.exists(key):
            return key, set()
        if solver.exists(key):
            key = book.keys.renew(kept)  # a stale variable of an earlier life
        values.insert(key, gtsam.Point3(*position))
        new_landmarks[kept] = np.asarray(position, dtype=np.float64)
        return key, set()
