"""The covisibility graph of keyframes: an edge weight is the number of landmarks two keyframes
share. It picks the local map for tracking, excludes already-connected keyframes from loop
candidates and gives the pose graph its edges."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

__all__ = ["CovisibilityGraph"]


class CovisibilityGraph:
    """Undirected weighted graph over keyframe ids (weights: shared landmarks)."""

    def __init__(self) -> None:
        self._edges: dict[int, Counter[int]] = {}
        self._order: list[int] = []

    def __contains__(self, kf: int) -> bool:
        return kf in self._edges

    def __len__(self) -> int:
        return len(self._edges)

    @property
    def keyframes(self) -> list[int]:
        """Keyframe ids in insertion order."""
        return list(self._order)

    def add_keyframe(self, kf: int, co_observers: Iterable[int]) -> None:
        """Add keyframe `kf`; `co_observers` lists, once per shared landmark, the other keyframes
        that observe a landmark `kf` observes (repeats count)."""
        if kf not in self._edges:
            self._edges[kf] = Counter()
            self._order.append(kf)
        self.add_shared(kf, co_observers)

    def add_shared(self, kf: int, co_observers: Iterable[int]) -> None:
        """Count one more shared landmark between `kf` and each listed keyframe."""
        mine = self._edges[kf]
        for other in co_observers:
            if other == kf or other not in self._edges:
                continue
            mine[other] += 1
            self._edges[other][kf] += 1

    def weight(self, a: int, b: int) -> int:
        """Landmarks shared by keyframes `a` and `b` (0 when unknown or unconnected)."""
        return self._edges.get(a, Counter()).get(b, 0)

    def neighbours(self, kf: int, min_shared: int = 1, limit: int | None = None) -> list[int]:
        """Keyframes sharing at least `min_shared` landmarks with `kf`, most shared first."""
        if kf not in self._edges:
            return []
        ranked = [k for k, w in self._edges[kf].most_common() if w >= min_shared]
        return ranked if limit is None else ranked[:limit]

    def edges(self, min_shared: int = 1) -> list[tuple[int, int, int]]:
        """Every edge (a, b, weight) with a < b and at least `min_shared` shared landmarks."""
        return [
            (a, b, w)
            for a, nb in self._edges.items()
            for b, w in nb.items()
            if a < b and w >= min_shared
        ]
