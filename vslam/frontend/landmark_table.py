"""The stereo front end's active landmarks: the table, fusing new triangulations into it, and
applying the back end's corrections to it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import transform_points
from vslam.types import FloatArray

__all__ = ["LandmarkTable", "stereo_weight"]


def stereo_weight(meas: np.ndarray, camera: StereoCamera) -> FloatArray:
    """(N,) fusion weight of stereo triangulations of (N, 3) (uL, uR, v) px: inverse depth
    variance (~ disparity^4)."""
    d = np.maximum(meas[:, 0] - meas[:, 1], 1e-3) / camera.fx
    return d**4


@dataclass
class LandmarkTable:
    """Active landmarks (ids sorted increasing).

    ids (N,) int64; pos (N, 3) world metres; px (N, 2) float32 left pixel in the last tracked
    image; born (N,) int64 frame index of creation; weight (N,) fusion weight.
    """

    ids: NDArray[np.int64]
    pos: FloatArray
    px: NDArray[np.float32]
    born: NDArray[np.int64]
    weight: FloatArray

    @classmethod
    def empty(cls) -> LandmarkTable:
        ids = np.zeros(0, np.int64)
        return cls(ids, np.zeros((0, 3)), np.zeros((0, 2), np.float32), ids.copy(), np.zeros(0))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def subset(self, sel: np.ndarray) -> LandmarkTable:
        return LandmarkTable(
            self.ids[sel], self.pos[sel], self.px[sel], self.born[sel], self.weight[sel]
        )

    def extend(self, other: LandmarkTable) -> LandmarkTable:
        return LandmarkTable(
            np.concatenate([self.ids, other.ids]),
            np.concatenate([self.pos, other.pos]),
            np.concatenate([self.px, other.px]),
            np.concatenate([self.born, other.born]),
            np.concatenate([self.weight, other.weight]),
        )

    def copy(self) -> LandmarkTable:
        return self.subset(slice(None))

    def relabeled(self, pairs: np.ndarray) -> LandmarkTable:
        """The table after a loop fused landmarks: rows (duplicate id, kept id) (P, 2) int64.
        A duplicate takes the kept id (and is dropped when the kept one is in the table too)."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if not len(pairs) or not len(self):
            return self
        table = self.copy()
        mapping = dict(zip(pairs[:, 0].tolist(), pairs[:, 1].tolist(), strict=True))
        present = set(table.ids.tolist())
        keep = np.ones(len(table), bool)
        for row, lid in enumerate(table.ids.tolist()):
            new = mapping.get(lid)
            if new is None:
                continue
            if new in present:
                keep[row] = False
            else:
                table.ids[row] = new
                table.born[row] = -1
                present.add(new)
        return table.subset(keep).sorted()

    def sorted(self) -> LandmarkTable:
        """The table in increasing id order (re-found landmarks have older ids)."""
        order = np.argsort(self.ids, kind="stable")
        return self.subset(order)

    def fuse(
        self,
        meas: FloatArray,
        has_r: NDArray[np.bool_],
        world_from_cam: FloatArray,
        camera: StereoCamera,
        min_depth: float,
        restart: bool = False,
    ) -> None:
        """Information-weighted average of the stored positions and new triangulations.

        Args:
            meas: (N, 3) (uL, uR, v) px, one row per landmark of the table.
            has_r: (N,) rows with a valid right match (the others are left alone).
            world_from_cam: (4, 4) pose of the left camera that measured them.
            min_depth: metres; nearer triangulations are ignored.
            restart: replace the stored positions and weights instead (after a change of the
                stereo calibration the earlier triangulations are biased).
        """
        idx = np.flatnonzero(has_r)
        if idx.size == 0:
            return
        pc = camera.triangulate(meas[idx])
        ok = np.isfinite(pc).all(axis=1) & (pc[:, 2] > min_depth)
        idx, pc = idx[ok], pc[ok]
        pw = transform_points(world_from_cam, pc)
        w_new = stereo_weight(meas[idx], camera)
        w_old = np.zeros_like(w_new) if restart else self.weight[idx]
        tot = w_old + w_new
        self.pos[idx] = (self.pos[idx] * w_old[:, None] + pw * w_new[:, None]) / tot[:, None]
        self.weight[idx] = tot

    def correct(
        self,
        landmark_positions: Mapping[int, np.ndarray] | tuple[np.ndarray, np.ndarray] | None,
        delta: FloatArray | None,
        ref: int | None,
    ) -> None:
        """Apply back-end corrections in place.

        Args:
            landmark_positions: {landmark id: (3,) world position} or (ids (L,), positions
                (L, 3)); ids that are not in the table are ignored.
            delta: (4, 4) world correction of keyframe `ref`; landmarks born after `ref` that
                `landmark_positions` does not mention are moved by it. None: none moved.
        """
        given = np.zeros(len(self), bool)
        if landmark_positions is not None and len(self):
            if isinstance(landmark_positions, tuple):
                ids = np.asarray(landmark_positions[0], dtype=np.int64).reshape(-1)
                P = np.asarray(landmark_positions[1], dtype=np.float64).reshape(-1, 3)
            else:
                ids = np.fromiter((int(k) for k in landmark_positions), np.int64)
                P = np.array([np.asarray(v, float).reshape(3) for v in landmark_positions.values()])
                P = P.reshape(-1, 3)
            pos_idx = np.searchsorted(self.ids, ids)
            pos_idx = np.clip(pos_idx, 0, len(self) - 1)
            hit = (self.ids[pos_idx] == ids) & np.isfinite(P).all(axis=1)
            self.pos[pos_idx[hit]] = P[hit]
            given[pos_idx[hit]] = True
        if delta is not None and ref is not None and len(self):
            move = ~given & (self.born > ref)
            if move.any():
                self.pos[move] = transform_points(delta, self.pos[move])
