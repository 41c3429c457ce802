"""Outlier culling: the chi-square test of measurements after a robust solve (ORB-SLAM style),
and the guards that keep every landmark and keyframe determined while measurements go.

Removals are scheduled here and applied by the next solve (iSAM2 removes factors by slot).
"""

from __future__ import annotations

import logging
from collections import deque

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vslam.backend.config import BackendConfig
from vslam.backend.graph import (
    MEASUREMENT_FACTORS,
    Factors,
    is_pose_key,
    keyframe_of,
    loose_keyframes,
)
from vslam.backend.keyframes import KeyframeBook
from vslam.backend.landmarks import MIN_DEPTH, LandmarkBook
from vslam.backend.solver import Solver
from vslam.geometry.gtsam_adapter import matrix_from_pose3
from vslam.geometry.se3 import invert_se3
from vslam.types import FloatArray

log = logging.getLogger(__name__)

# Solves after which a landmark's only stereo measurement is tested again.
_LONE_RECHECK_SOLVES = 5
# A keyframe that moves more than this since its measurements were tested has them tested again.
_RETEST_MOVE_M = 0.25
_RETEST_MOVE_RAD = 0.05

# (solve count when queued, slot, factor): queued when the solve added it or when read from its
# slot for a test again.
Queued = tuple[int, int, gtsam.NonlinearFactor]


class OutlierCuller:
    """Chi-square culling of measurements, with the removals and ties it schedules.

    Attributes:
        removals: factor slots to remove at the next solve.
        ties: odometry factors that keep keyframes the removals would cut loose on the map,
            applied with those removals.
        solves: solves so far (the test's clock).
        far_tested: landmarks found beyond max_depth and tested again.
    """

    def __init__(
        self,
        config: BackendConfig,
        solver: Solver,
        landmarks: LandmarkBook,
        keyframes: KeyframeBook,
        factors: Factors,
    ):
        self.config = config
        self.solver = solver
        self.landmarks = landmarks
        self.keyframes = keyframes
        self.factors = factors
        self.removals: list[int] = []
        self.ties = gtsam.NonlinearFactorGraph()
        self.solves = 0
        self.far_tested = 0
        # Measurements waiting for their test, stereo and monocular (the delays differ).
        self._queues: tuple[deque[Queued], deque[Queued]] = (deque(), deque())
        # Stereo measurements that passed as their landmark's only one, tested again once the
        # estimate has settled.
        self._recheck: deque[Queued] = deque()
        self._tested_pose: dict[int, gtsam.Pose3] = {}  # keyframe pose when last tested
        self._hold_until = 0  # no test while solves <= this (see hold)

    @property
    def enabled(self) -> bool:
        cfg = self.config
        return cfg.outlier_chi2_stereo is not None or cfg.outlier_chi2_mono is not None

    def reset(self) -> None:
        """Forget what refers to the solver's slots (before a rebuild)."""
        self.removals = []
        self.ties = gtsam.NonlinearFactorGraph()
        for queue in self._queues:
            queue.clear()
        self._recheck.clear()

    def hold(self, solves: int) -> None:
        """Test nothing during the next `solves` solves (measurements stay queued).

        A loop closure moves keyframes by up to metres; its measurements, and those of the
        keyframes it moves, are only meaningful to test once the estimate has settled."""
        self._hold_until = max(self._hold_until, self.solves + solves)

    def take_removals(self) -> list[int]:
        removals, self.removals = sorted(set(self.removals)), []
        return removals

    def queue(self, graph: gtsam.NonlinearFactorGraph, result: gtsam.ISAM2Result) -> list[Queued]:
        """Queue the measurements `graph` just added for their test; returns them."""
        indices = list(result.getNewFactorsIndices())
        if len(indices) != graph.size():
            return []
        fresh = []
        for slot, i in zip(indices, range(graph.size()), strict=True):
            factor = graph.at(i)
            if isinstance(factor, MEASUREMENT_FACTORS):
                entry = (self.solves, int(slot), factor)
                fresh.append(entry)
                mono = isinstance(factor, gtsam.GenericProjectionFactorCal3_S2)
                self._queues[mono].append(entry)
        return fresh

    def measurements_on(self, key: int) -> list[Queued]:
        """The solver's measurement factors on variable `key`, queued as of this solve."""
        graph = self.solver.factor_slots()
        return [
            (self.solves, slot, graph.at(slot))
            for slot in self.solver.slots_of(key)
            if graph.exists(slot) and isinstance(graph.at(slot), MEASUREMENT_FACTORS)
        ]

    def fits(self, factor: gtsam.NonlinearFactor, values: gtsam.Values) -> bool:
        """Whether a measurement passes its chi-square test at `values` (always, when its test
        is off)."""
        cfg = self.config
        stereo = isinstance(factor, gtsam.GenericStereoFactor3D)
        limit = cfg.outlier_chi2_stereo if stereo else cfg.outlier_chi2_mono
        residual = factor.unwhitenedError(values)
        return limit is None or float(residual @ residual) * (1.0 / cfg.pixel_sigma**2) <= limit

    def _moved_keyframe_measurements(self, candidates: set[int]) -> list[Queued]:
        """The measurements of keyframes among `candidates` that moved more than
        `_RETEST_MOVE_M` / `_RETEST_MOVE_RAD` since their measurements were last tested: a test
        holds only at the estimate of its moment, and a keyframe corrected after a bad guess
        leaves measurements that fitted the wrong pose."""
        out: list[Queued] = []
        for k in candidates:
            if not self.solver.exists(X(k)):
                continue
            now = self.solver.pose(X(k))
            then = self._tested_pose.get(k)
            if then is None:
                self._tested_pose[k] = now
                continue
            rel = then.between(now)
            if (
                np.linalg.norm(rel.translation()) <= _RETEST_MOVE_M
                and np.linalg.norm(gtsam.Rot3.Logmap(rel.rotation())) <= _RETEST_MOVE_RAD
            ):
                continue
            self._tested_pose[k] = now
            out.extend(self.measurements_on(X(k)))
        return out

    def far_landmarks(self) -> tuple[list[int], list[Queued]]:
        """Landmarks estimated farther than `max_depth` from every keyframe in the solver.

        The depth gate keeps such points out when they are triangulated, so one found there has
        drifted: a measurement that passed its test at the estimate of that moment no longer
        holds it, and it sits in the robust kernel's tail. Its measurements are tested at the
        current estimate. Returns the ids of the landmarks none of whose measurements fits
        (they go whole), and the measurements of the others (tested again one by one).
        """
        cfg = self.config
        if not self.landmarks.in_graph or not self.enabled:
            return [], []
        est = self.solver.estimate()
        keys = np.asarray(est.keys(), dtype=np.uint64)
        point_keys = keys[(keys >> np.uint64(56)) != ord("x")]
        points = gtsam.utilities.extractPoint3(est).reshape(-1, 3)
        # The solver's keyframes only (the window, in fixed-lag mode), so the cost does not grow
        # with the trajectory.
        centres = gtsam.utilities.extractPose3(est).reshape(-1, 12)[:, 9:]
        if not len(points) or not len(centres) or len(points) != len(point_keys):
            return [], []
        distance, _ = cKDTree(centres).query(points)
        far = point_keys[~(distance <= cfg.max_depth)]
        self.far_tested += int(far.size)
        whole: list[int] = []
        partial: list[Queued] = []
        for key in far.tolist():
            lid = self.landmarks.id_of(key)
            if lid is None:
                continue
            queued = self.measurements_on(key)
            if queued and not any(self.fits(factor, est) for _, _, factor in queued):
                whole.append(lid)
            else:
                partial.extend(queued)
        return whole, partial

    def schedule(
        self,
        fresh: list[Queued],
        active: set[int] = frozenset(),
        extra: list[Queued] | tuple[()] = (),
        drop: list[int] | tuple[()] = (),
    ) -> None:
        """Mark measurements for removal at the next solve.

        - `fresh` (just added): those whose landmark the solve put behind the camera; GTSAM's
          factor gives such a point no information.
        - Queued ones `outlier_check_delay_stereo` / `_mono` solves old: those that fail the
          chi-square test at the current estimate.
        - Stereo measurements that passed as their landmark's only one, `_LONE_RECHECK_SOLVES`
          solves later (at the first test a new landmark fits by construction).
        - The measurements of keyframes in `active` that moved since their test, and `extra`
          ones: tested again.
        - Every measurement of the landmarks in `drop`.

        A measurement goes only if its landmark keeps a stereo measurement (stereo) or two views
        (mono); a landmark that cannot spare it is dropped whole.
        """
        if self.solves <= self._hold_until:
            return
        cfg = self.config
        book = self.landmarks
        due = []
        delays = (cfg.outlier_check_delay_stereo, cfg.outlier_check_delay_mono)
        for queue, delay in zip(self._queues, delays, strict=True):
            while queue and self.solves - queue[0][0] >= delay:
                due.append(queue.popleft())
        rechecks = []
        while self._recheck and self.solves - self._recheck[0][0] >= _LONE_RECHECK_SOLVES:
            rechecks.append(self._recheck.popleft())
        if active and self.solver.fixed_lag is None:
            rechecks.extend(self._moved_keyframe_measurements(active))
        rechecks.extend(extra)
        if not self.enabled:
            due = rechecks = []
        if not due and not fresh and not rechecks and not drop:
            return
        solver_graph = self.solver.factor_slots()
        estimates = gtsam.Values()

        def in_slot(slot: int, factor: gtsam.NonlinearFactor) -> bool:
            return bool(solver_graph.exists(slot) and solver_graph.at(slot).equals(factor, 1e-12))

        start = len(self.removals)
        now = self.solves if self.solver.fixed_lag is None else None
        fresh_keys = [tuple(factor.keys()) for _, _, factor in fresh]
        points: dict[int, FloatArray] = {}
        ahead = self._in_front(fresh_keys, [e[0] == now for e in fresh], points)
        in_estimates: set[int] = set()
        dropped = sum(self.drop_landmark(lid) for lid in drop)
        for chi2_test, recheck, entries in (
            (False, False, fresh),
            (True, False, due),
            (True, True, rechecks),
        ):
            for i, (queued_at, slot, factor) in enumerate(entries):
                stereo = isinstance(factor, gtsam.GenericStereoFactor3D)
                limit = cfg.outlier_chi2_stereo if stereo else cfg.outlier_chi2_mono
                if chi2_test and limit is None:
                    continue
                if not chi2_test and ahead[i]:
                    continue  # in front of the camera: nothing to remove
                pose_key, point_key = fresh_keys[i] if not chi2_test else factor.keys()
                lid = book.id_of(point_key)
                if lid is None:
                    continue  # dropped meanwhile
                # An entry queued at this solve was just added to, or read from, its slot; in
                # full smoothing nothing removed it since (fixed lag may have marginalised it).
                current = queued_at == now
                if not current and not (
                    self.solver.exists(pose_key) and self.solver.exists(point_key)
                ):
                    continue  # marginalised or dropped meanwhile
                if chi2_test and not current and not in_slot(slot, factor):
                    continue  # no longer in that slot
                if chi2_test:
                    if pose_key not in in_estimates:
                        estimates.insert(pose_key, self.solver.pose(pose_key))
                        in_estimates.add(pose_key)
                    if point_key not in in_estimates:
                        point = points.get(point_key)
                        if point is None:
                            point = self.solver.point(point_key)
                        estimates.insert(point_key, gtsam.Point3(point))
                        in_estimates.add(point_key)
                    if self.fits(factor, estimates):
                        if stereo and not recheck and book.stereo_count.get(lid, 0) <= 1:
                            self._recheck.append((self.solves, slot, factor))
                        continue
                n_stereo = book.stereo_count.get(lid, 0)
                n_mono = book.mono_count.get(lid, 0)
                if not stereo and n_stereo == 0 and (not chi2_test or n_mono < 3):
                    # A monocular point behind a camera has diverged, and one with a single
                    # view left would have a free depth: the landmark goes whole.
                    dropped += self.drop_landmark(lid)
                    continue
                if stereo and n_stereo < 2 and n_mono == 0 and chi2_test:
                    # A landmark whose one measurement does not fit it: nothing holds it.
                    dropped += self.drop_landmark(lid)
                    continue
                if not chi2_test and not in_slot(slot, factor):
                    continue  # (fixed lag) marginalised in the solve that added it
                if stereo and n_stereo >= 2:
                    book.stereo_count[lid] = n_stereo - 1
                elif not stereo:
                    book.mono_count[lid] = n_mono - 1
                else:
                    continue
                self.removals.append(slot)
        if dropped:
            log.debug("outlier test: dropped %d landmarks", dropped)
        new = self.removals[start:]
        if new and self._may_cut_keyframes_loose(solver_graph, new):
            self._tie_loose_keyframes(solver_graph)

    def _in_front(
        self, keys: list[tuple[int, ...]], current: list[bool], points: dict[int, FloatArray]
    ) -> NDArray[np.bool_]:
        """(E,) whether each measurement's landmark is more than `MIN_DEPTH` in front of its
        keyframe at the current estimate (False where either variable left the solver), for
        the E measurements of `keys` (pose key, point key) at once. `current` (E,) marks those
        queued at this solve in full smoothing, whose variables exist; the points fetched are
        added to `points` (key -> (3,) world position, metres)."""
        out = np.zeros(len(keys), dtype=bool)
        rows, poses = [], {}
        for i, (pose_key, point_key) in enumerate(keys):
            if not current[i] and not (
                self.solver.exists(pose_key) and self.solver.exists(point_key)
            ):
                continue
            if pose_key not in poses:
                poses[pose_key] = invert_se3(matrix_from_pose3(self.solver.pose(pose_key)))
            if point_key not in points:
                points[point_key] = self.solver.point(point_key)
            rows.append(i)
        if rows:
            cam_from_world = np.array([poses[keys[i][0]] for i in rows])  # (R, 4, 4)
            world = np.array([points[keys[i][1]] for i in rows])  # (R, 3)
            depth = np.einsum("rj,rj->r", cam_from_world[:, 2, :3], world) + cam_from_world[:, 2, 3]
            out[rows] = depth > MIN_DEPTH
        return out

    def drop_landmark(self, lid: int) -> bool:
        """Remove every factor on landmark `lid` at the next solve (GTSAM then removes the
        variable; a later sighting creates a new one).

        Returns False, and drops nothing, when a fixed-lag marginal holds the landmark:
        removing that factor would take the prior of every variable it holds with it.
        """
        graph = self.solver.factor_slots()
        slots = self.solver.slots_of(self.landmarks.key(lid))
        if not all(isinstance(graph.at(i), MEASUREMENT_FACTORS) for i in slots if graph.exists(i)):
            return False
        self.removals.extend(slots)
        self.landmarks.retire(lid)
        self.landmarks.dropped += 1
        return True

    def _may_cut_keyframes_loose(
        self, solver_graph: gtsam.NonlinearFactorGraph, slots: list[int]
    ) -> bool:
        """Whether removing `slots` takes a quarter of some keyframe's factors, leaves it fewer
        than twice `min_pose_observations`, or brings the removals from it to half its links
        to the map (the cheap test before the connectivity check).

        When most of a keyframe's measurements fail together its pose is wrong, and its links
        to the map may be what goes."""
        removed: dict[int, int] = {}
        for slot in set(slots):
            if solver_graph.exists(slot):
                for key in solver_graph.at(slot).keys():
                    if is_pose_key(key):
                        removed[key] = removed.get(key, 0) + 1
        floor = 2 * self.config.min_pose_observations
        kfs = self.keyframes
        loose = False
        for key, n in removed.items():
            kf = keyframe_of(key)
            kfs.removed[kf] = kfs.removed.get(kf, 0) + n
            total = len(self.solver.slots_of(key))
            links = kfs.links.get(kf, total)
            if 4 * n >= total or total - n < floor or 0 < links <= 2 * kfs.removed[kf]:
                loose = True
        return loose

    def _tie_loose_keyframes(self, solver_graph: gtsam.NonlinearFactorGraph) -> None:
        """Tie the keyframes that the pending removals would cut off from the gauge to the map.

        What is left after the removals can be a keyframe, or a group sharing only their own
        landmarks, that nothing ties to the first pose: a free rigid motion, which Cholesky
        refuses and QR solves with enormous steps. Each such group is tied to the keyframe
        before it by an odometry factor at the current relative estimate.
        """
        removed = set(self.removals)
        factors = [
            solver_graph.at(slot)
            for slot in range(solver_graph.size())
            if slot not in removed and solver_graph.exists(slot)
        ]
        # Ties already pending (an earlier test of the same update) hold their keyframes.
        factors += [self.ties.at(i) for i in range(self.ties.size())]
        # This update's keyframes are in the solver but not yet in KeyframeBook.in_graph.
        in_solver = [k for k in self.keyframes.order if self.solver.exists(X(k))]
        for k, prev in loose_keyframes(factors, in_solver, self.config.min_pose_observations):
            rel = self.solver.pose(X(prev)).between(self.solver.pose(X(k)))
            self.ties.add(self.factors.odometry(X(prev), X(k), rel))
            log.warning(
                "keyframe %d lost its link to the map in the outlier test; tied to keyframe %d "
                "by an odometry factor",
                k,
                prev,
            )
