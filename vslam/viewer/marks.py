"""Loop closures and relocalisations as the viewer keeps them: which keyframes a loop joins,
which frames were relocalised.

Only frame indices are stored; positions are looked up in the `MapModel` when drawn, so a loop
edge follows its keyframes and a relocalisation mark follows its frame when the back end (or
the final result) moves them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.types import FloatArray


@dataclass(frozen=True)
class LoopEdge:
    """A loop closure between keyframes `query` and `match` (frame indices)."""

    query: int
    match: int


@dataclass(frozen=True)
class RelocalizationMark:
    """Frame `index` was relocalised against keyframe `match`.

    Attributes:
        world_from_cam: (4, 4) pose reported when it was relocalised, drawn until the frame
            itself is in the model (then the frame's latest pose is used).
    """

    index: int
    match: int
    world_from_cam: FloatArray


class LoopMarks:
    """The loop edges and relocalisation marks of a run, in the order they happened.

    `version` is bumped whenever one is added (the scene compares it).
    """

    def __init__(self) -> None:
        self._loops: list[LoopEdge] = []
        self._relocs: list[RelocalizationMark] = []
        self.version = 0

    def add_loop(self, query: int, match: int) -> None:
        edge = LoopEdge(int(query), int(match))
        if edge not in self._loops:
            self._loops.append(edge)
            self.version += 1

    def add_relocalization(self, index: int, match: int, world_from_cam: np.ndarray) -> None:
        pose = np.array(world_from_cam, dtype=np.float64).reshape(4, 4)
        self._relocs = [m for m in self._relocs if m.index != int(index)]
        self._relocs.append(RelocalizationMark(int(index), int(match), pose))
        self.version += 1

    @property
    def loops(self) -> list[LoopEdge]:
        return list(self._loops)

    @property
    def relocalizations(self) -> list[RelocalizationMark]:
        return list(self._relocs)
