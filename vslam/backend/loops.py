"""Loop closure in the iSAM2 graph: relative-pose loop factors, landmark fusion, and the
pose-graph route for large corrections.

A verified loop reaches the back end in one of two ways, both solved by the next iSAM2 update
with no batch step: re-observations of old landmarks (`fuse_landmarks`: the duplicates a front
end created on its way back are merged into the landmarks they duplicate) and/or a
relative-pose factor between the two keyframes (`add_loop`). A correction of metres or degrees
is beyond the one Gauss-Newton step an update takes from the drifted linearisation point; for
it, `correct_loop_with_pose_graph` bends the keyframes' pose graph first (`pose_graph`), moves
every landmark with its anchor keyframe, and restarts iSAM2 there (a one-off re-factorisation).

`LoopClosureMixin` puts the API on `Isam2Backend`; `LoopCloser` holds the pending loop content.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import NDArray
from scipy.sparse import coo_matrix

from vslam.backend.fusion import Fusion, FusionResult, without_repeats
from vslam.backend.graph import is_pose_key, keyframe_of
from vslam.backend.pose_graph import (
    PoseEdge,
    PoseGraphReport,
    checked_sigmas,
    optimize_pose_graph,
)
from vslam.backend.reports import UpdateReport
from vslam.geometry.gtsam_adapter import pose3_from_matrix
from vslam.geometry.se3 import check_se3, invert_se3, rotation_angle
from vslam.types import FloatArray

if TYPE_CHECKING:
    from vslam.backend.isam2 import Isam2Backend

log = logging.getLogger(__name__)


@dataclass
class LoopUpdate:
    """The loop content one update takes: loop factors added, and what fusion did."""

    loop_factors: int
    fusion: FusionResult


class LoopCloser:
    """The loop factors and fusions waiting for the next update, and the alias table."""

    def __init__(self, backend: Isam2Backend):
        self._backend = backend
        self.fusion = Fusion(backend)
        self._factors = gtsam.NonlinearFactorGraph()
        self._loop_keyframes: set[int] = set()

    @property
    def pending(self) -> bool:
        """Whether loop factors or fusions wait for the next update."""
        return bool(self._factors.size() or self.fusion.pending)

    # ----------------------------------------------------------------- input
    def aliased(
        self,
        ids: NDArray[np.int64] | None,
        meas: FloatArray | None,
        extra_ids: NDArray[np.int64] | None,
        extra_uv: FloatArray | None,
        guesses: dict[int, FloatArray],
    ) -> tuple[
        NDArray[np.int64] | None,
        FloatArray | None,
        NDArray[np.int64] | None,
        FloatArray | None,
        dict[int, FloatArray],
    ]:
        """A keyframe's sightings with fused ids replaced by the ids they were fused into; a
        landmark then named twice keeps its first sighting (the others become NaN, gated)."""
        aliases = self.fusion.aliases
        if not len(aliases):
            return ids, meas, extra_ids, extra_uv, guesses
        taken: set[int] = set()
        if ids is not None and meas is not None:
            ids = aliases.map_ids(ids)
            meas = without_repeats(ids, meas)
            taken = set(ids.tolist())
        if extra_ids is not None and extra_uv is not None:
            extra_ids = aliases.map_ids(extra_ids)
            extra_uv = without_repeats(extra_ids, extra_uv, taken)
        mapped: dict[int, FloatArray] = {}
        for lid, guess in guesses.items():
            mapped.setdefault(aliases.resolve(lid), guess)
        return ids, meas, extra_ids, extra_uv, mapped

    def check_loop(
        self, kf_a: int, kf_b: int, a_from_b: np.ndarray, sigmas: np.ndarray
    ) -> tuple[FloatArray, FloatArray]:
        """The checked (4, 4) a_from_b and (6,) sigmas of a loop between two keyframes.

        Raises:
            ValueError: a keyframe the back end does not hold (never added, or out of the
                fixed-lag window), the same keyframe twice, a_from_b not a finite rigid (4, 4)
                transform, or sigmas that are not 6 positive finite values.
        """
        backend = self._backend
        if kf_a == kf_b:
            raise ValueError(f"a loop needs two keyframes, got {kf_a} twice")
        for name, kf in (("kf_a", kf_a), ("kf_b", kf_b)):
            if kf not in backend.kf_book.clock:
                raise ValueError(f"loop {name}={kf} is not a keyframe of the back end")
            if not backend._in_window(kf):
                raise ValueError(
                    f"loop {name}={kf} has left the fixed-lag window: its pose is no longer a "
                    "variable of the solver"
                )
        rel = check_se3(a_from_b, f"loop {kf_a}->{kf_b} a_from_b", 1e-4)
        return rel, checked_sigmas(sigmas, f"loop {kf_a}->{kf_b} sigmas")

    def add_loop(self, kf_a: int, kf_b: int, a_from_b: np.ndarray, sigmas: np.ndarray) -> None:
        """Stage a robust BetweenFactorPose3 X(kf_a) -> X(kf_b) for the next update."""
        rel, sig = self.check_loop(kf_a, kf_b, a_from_b, sigmas)
        self._factors.add(self.loop_factor(kf_a, kf_b, rel, sig))
        self._loop_keyframes.update((kf_a, kf_b))

    def loop_factor(
        self, kf_a: int, kf_b: int, a_from_b: FloatArray, sigmas: FloatArray
    ) -> gtsam.BetweenFactorPose3:
        """The loop factor: a_from_b with diagonal sigmas, in the measurements' robust kernel
        (a wrong loop is bounded, as a wrong measurement is)."""
        backend = self._backend
        noise = backend.factors.robust(gtsam.noiseModel.Diagonal.Sigmas(sigmas))
        return gtsam.BetweenFactorPose3(X(kf_a), X(kf_b), pose3_from_matrix(a_from_b), noise)

    # ----------------------------------------------------------------- at update
    def take(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        new_landmarks: dict[int, FloatArray],
        covisible: set[int],
    ) -> tuple[gtsam.NonlinearFactorGraph, LoopUpdate]:
        """Put the pending loop factors and fusions into the update being prepared (see
        `Fusion.apply`); returns the update's graph and what went in."""
        graph, fused = self.fusion.apply(graph, values, new_landmarks, covisible)
        loops = self._factors.size()
        if loops:
            graph.push_back(self._factors)
            covisible.update(self._loop_keyframes)
            self._factors = gtsam.NonlinearFactorGraph()
            self._loop_keyframes = set()
        return graph, LoopUpdate(loops, fused)

    # ----------------------------------------------------------------- the pose-graph route
    def correction(self, kf_a: int, kf_b: int, a_from_b: FloatArray) -> tuple[float, float]:
        """How far the loop moves kf_b from its current estimate, keeping kf_a: (m, degrees)."""
        backend = self._backend
        wanted = backend.pose(kf_a) @ a_from_b
        now = backend.pose(kf_b)
        delta = invert_se3(now) @ wanted
        return float(np.linalg.norm(delta[:3, 3])), math.degrees(rotation_angle(delta[:3, :3]))

    def keyframe_edges(self, poses: dict[int, FloatArray]) -> list[PoseEdge]:
        """The keyframes' pose graph at the current estimate: an edge between consecutive
        keyframes, and between keyframes sharing `pose_graph_min_shared` landmarks (sigmas in
        the config's docstring)."""
        backend, cfg = self._backend, self._backend.config
        order = [k for k in backend.kf_book.order if k in poses]
        index = {k: i for i, k in enumerate(order)}
        rows: list[int] = []
        cols: list[int] = []
        for j, observers in enumerate(backend.lm_book.observers.values()):
            for k in set(observers):
                if k in index:
                    rows.append(index[k])
                    cols.append(j)
        n = len(order)
        incidence = coo_matrix(
            (np.ones(len(rows)), (rows, cols)), shape=(n, max(1, len(backend.lm_book.observers)))
        ).tocsr()
        shared = (incidence @ incidence.T).tocoo()
        counts = {
            (int(i), int(j)): int(c)
            for i, j, c in zip(shared.row, shared.col, shared.data, strict=True)
            if i < j
        }
        for i in range(n - 1):
            counts.setdefault((i, i + 1), 0)
        stacked = np.stack([poses[k] for k in order])
        inverse = invert_se3(stacked)
        strong = np.array([cfg.pose_graph_rot_sigma] * 3 + [cfg.pose_graph_trans_sigma] * 3)
        weak = np.array([cfg.odometry_rot_sigma] * 3 + [cfg.odometry_trans_sigma] * 3)
        edges = []
        for (i, j), count in sorted(counts.items()):
            if count < cfg.pose_graph_min_shared:
                if j != i + 1:
                    continue
                sigmas = weak
            else:
                sigmas = strong * math.sqrt(cfg.pose_graph_min_shared / count)
            edges.append(PoseEdge(order[i], order[j], inverse[i] @ stacked[j], sigmas))
        return edges

    def correct_with_pose_graph(
        self, kf_a: int, kf_b: int, a_from_b: np.ndarray, sigmas: np.ndarray
    ) -> tuple[UpdateReport, PoseGraphReport]:
        """The pose-graph route (see `LoopClosureMixin.correct_loop_with_pose_graph`)."""
        backend = self._backend
        if backend.fixed_lag:
            raise ValueError(
                "correct_loop_with_pose_graph is not supported in fixed-lag mode: the keyframes "
                "marginalised out of the window cannot be moved; use full smoothing"
            )
        rel, sig = self.check_loop(kf_a, kf_b, a_from_b, sigmas)
        if backend.has_staged():
            backend.update()  # the pose graph is built from the solver's estimate
        t0 = time.perf_counter()
        poses = backend.poses()
        edges = self.keyframe_edges(poses)
        edges.append(PoseEdge(kf_a, kf_b, rel, sig, robust=True))
        first = backend.kf_book.order[0]
        corrected, pg_report = optimize_pose_graph(poses, edges, [first])
        est = backend.solver.estimate()
        values = gtsam.Values()
        book = backend.lm_book
        ids = list(corrected)
        after = np.stack([corrected[k] for k in ids])
        moves = dict(zip(ids, after @ invert_se3(np.stack([poses[k] for k in ids])), strict=True))
        for key in est.keys():
            if is_pose_key(key):
                values.insert(key, pose3_from_matrix(corrected[keyframe_of(key)]))
                continue
            p = np.asarray(est.atPoint3(key))
            lid = book.id_of(key)
            observers = book.observers.get(lid, []) if lid is not None else []
            anchor = next((k for k in observers if k in corrected), None)
            if anchor is not None:
                move = moves[anchor]
                p = move[:3, :3] @ p + move[:3, 3]
            values.insert(key, gtsam.Point3(*p))
        loop = gtsam.NonlinearFactorGraph()
        loop.add(self.loop_factor(kf_a, kf_b, rel, sig))
        result = self.refactorize(values, loop)
        report = UpdateReport(
            keyframe_ids=(),
            new_factors=1,
            new_landmarks=0,
            gated=0,
            variables_reeliminated=result.getVariablesReeliminated(),
            variables_relinearized=result.getVariablesRelinearized(),
            cliques=result.getCliques(),
            error_before=None,
            error_after=None,
            marginalized=0,
            recovered=False,
            duration_ms=(time.perf_counter() - t0) * 1e3,
            loop_factors=1,
            refactorized=True,
        )
        backend.record(report)
        log.info(
            "loop %d->%d closed through the pose graph: %d poses, %d edges, error %.4g -> %.4g",
            kf_a,
            kf_b,
            pg_report.poses,
            pg_report.edges,
            pg_report.error_before,
            pg_report.error_after,
        )
        return report, pg_report

    def refactorize(
        self, values: gtsam.Values, extra: gtsam.NonlinearFactorGraph
    ) -> gtsam.ISAM2Result:
        """Rebuild iSAM2 from its factors (less the pending removals, plus the pending ties
        and `extra`) linearised at `values`, which must hold every variable: a one-off batch
        elimination at a new linearisation point. Raises SolverError as update() would."""
        backend = self._backend
        removed = set(backend.culler.take_removals())
        slots = backend.solver.factor_slots()
        graph = gtsam.NonlinearFactorGraph()
        for i in range(slots.size()):
            if slots.exists(i) and i not in removed:
                graph.push_back(slots.at(i))
        graph.push_back(backend.culler.ties)
        graph.push_back(extra)
        used = set(graph.keyVector())
        init = gtsam.Values()
        for key in values.keys():
            if key in used:
                init.insert(key, values.atPose3(key) if is_pose_key(key) else values.atPoint3(key))
        backend.culler.reset()  # its slots refer to the solver being replaced
        backend.solver.reset()
        backend._pose_cache.clear()
        backend._young.clear()
        backend._isam_updates = 1
        return backend.solver.update(graph, init, [])


class LoopClosureMixin:
    """The loop-closure API of `Isam2Backend` (full docs here, logic in `LoopCloser`)."""

    loops: LoopCloser

    def fuse_landmarks(self, pairs: np.ndarray) -> int:
        """Fuse duplicate landmarks into the ones they duplicate, at the next `update()`.

        Each duplicate's measurements are re-expressed on the kept landmark and its variable
        leaves the graph, in one incremental iSAM2 update (factor removal by slot plus the new
        factors). Later `add_keyframe` sightings of a duplicate id go to the kept landmark, so a
        front end that still holds the old id stays safe. Chains (a -> b, then b -> c) resolve
        to the last id. A keyframe that measures both landmarks keeps the kept landmark's
        measurement. A kept id that is not in the graph yet takes over the duplicate's variable;
        a duplicate that is not in the graph (never seen, gated out, staged and dropped) only
        gets the alias. `landmarks()` then reports the kept id only.

        Args:
            pairs: (P, 2) int landmark ids, rows (duplicate_id, kept_id).
        Returns:
            The number of pairs recorded (a pair whose ids already stand for one landmark, e.g.
            the reverse of an earlier pair, is void).
        Raises:
            ValueError: not (P, 2) integers, an id outside [0, 2**56), a row fusing an id into
                itself, or fixed-lag mode (not supported: a kept landmark may have been
                marginalised out of the window).
        """
        return self.loops.fusion.add(pairs)

    def canonical_landmark_ids(self, ids: np.ndarray) -> NDArray[np.int64]:
        """(K,) landmark ids with each fused id replaced by the id it was fused into."""
        return self.loops.fusion.aliases.map_ids(np.asarray(ids, dtype=np.int64).reshape(-1))

    def add_loop(self, kf_a: int, kf_b: int, a_from_b: np.ndarray, sigmas: np.ndarray) -> None:
        """Stage a relative-pose loop factor between two keyframes for the next `update()`.

        The factor is a BetweenFactorPose3 on the `world_from_cam` poses X(kf_a), X(kf_b) in
        the measurements' robust kernel, solved incrementally by the next update (use
        `loop_needs_pose_graph` to decide whether the correction is small enough for that).

        Args:
            kf_a, kf_b: keyframes in the back end (added, and in the fixed-lag window if any).
            a_from_b: (4, 4) cam_a_from_cam_b = world_from_a^-1 world_from_b.
            sigmas: (6,) standard deviations (rx, ry, rz rad, tx, ty, tz m), GTSAM's Pose3
                tangent order, in frame b.
        Raises:
            ValueError: an unknown keyframe, one out of the window, kf_a == kf_b, a_from_b not a
                finite rigid transform, or sigmas that are not 6 positive finite values.
        """
        self.loops.add_loop(kf_a, kf_b, a_from_b, sigmas)

    def loop_correction(self, kf_a: int, kf_b: int, a_from_b: np.ndarray) -> tuple[float, float]:
        """(m, degrees): how far a loop a_from_b (4, 4) moves kf_b from its current estimate
        when kf_a stays (both keyframes must be in the solver)."""
        rel = check_se3(a_from_b, f"loop {kf_a}->{kf_b} a_from_b", 1e-4)
        return self.loops.correction(kf_a, kf_b, rel)

    def loop_needs_pose_graph(self, kf_a: int, kf_b: int, a_from_b: np.ndarray) -> bool:
        """Whether the loop's correction exceeds `config.loop_pose_graph_translation` or
        `loop_pose_graph_rotation_deg`: then use `correct_loop_with_pose_graph`, not `add_loop`
        alone."""
        metres, degrees = self.loop_correction(kf_a, kf_b, a_from_b)
        cfg = self.config  # type: ignore[attr-defined]
        too_far = metres > cfg.loop_pose_graph_translation
        return too_far or degrees > cfg.loop_pose_graph_rotation_deg

    def correct_loop_with_pose_graph(
        self, kf_a: int, kf_b: int, a_from_b: np.ndarray, sigmas: np.ndarray
    ) -> tuple[UpdateReport, PoseGraphReport]:
        """Close a loop with a large correction through the keyframes' pose graph, then go on
        with iSAM2.

        Use it instead of `add_loop` alone when the correction is larger than
        `config.loop_pose_graph_translation` (m) or `loop_pose_graph_rotation_deg`
        (`loop_needs_pose_graph`): one iSAM2 update takes one Gauss-Newton step from the drifted
        linearisation point, and the robust kernels and outlier test would meet residuals of
        metres. Steps: anything staged is updated first; the pose graph (consecutive keyframes,
        keyframes sharing landmarks, all at their current relative estimate, plus the loop
        edge) is optimised with the first keyframe fixed; each landmark moves with its anchor
        keyframe (the first that observes it: p' = T'_anchor T_anchor^-1 p); iSAM2 is rebuilt
        from all its factors and the loop factor at that corrected point (a one-off
        re-factorisation, reported with `refactorized=True`). Later updates go on
        incrementally from there; fuse the loop's landmarks after this call.

        Args:
            kf_a, kf_b, a_from_b, sigmas: the loop, as in `add_loop`.
        Returns:
            The re-factorisation's report (also in `reports`) and the pose graph's.
        Raises:
            ValueError: bad loop input (as in `add_loop`), or fixed-lag mode (not supported).
        """
        return self.loops.correct_with_pose_graph(kf_a, kf_b, a_from_b, sigmas)
