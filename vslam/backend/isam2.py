"""Incremental bundle adjustment with GTSAM's iSAM2: the back end's facade.

Keyframe poses are `world_from_cam` variables X(k); landmarks are Point3 variables in the world
frame (keys in `graph.LandmarkKeys`). Stereo keyframes give `GenericStereoFactor3D`s, monocular
ones `GenericProjectionFactorCal3_S2`s, all with a robust kernel. Input is checked at the door
(`add_keyframe`) and gated before it reaches the graph (`landmarks`); measurements that stop
fitting are culled (`culling`); if GTSAM still meets an indeterminate system the solver is
rebuilt without the culprit and the map is kept (`recovery`).
"""

from __future__ import annotations

import logging
import time
from collections import deque

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import NDArray

from vslam.backend import recovery
from vslam.backend.config import BackendConfig
from vslam.backend.culling import OutlierCuller
from vslam.backend.graph import (
    Factors,
    is_pose_key,
    isam2_params,
    keyframe_of,
    pose_groups,
)
from vslam.backend.inputs import checked_guesses, checked_sightings
from vslam.backend.keyframes import (
    KeyframeBook,
    freeze_leaving_window,
    known_sightings,
    refine_pose_guess,
)
from vslam.backend.landmarks import (
    CachedPose,
    LandmarkBook,
    LandmarkStager,
    Staged,
)
from vslam.backend.loops import LoopCloser, LoopClosureMixin
from vslam.backend.recalibrate import shift_disparities
from vslam.backend.reports import BackendStats, UndeterminedPoseError, UpdateReport
from vslam.backend.solver import Solver, SolverError
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.gtsam_adapter import matrix_from_pose3, pose3_from_matrix
from vslam.geometry.se3 import check_se3, invert_se3
from vslam.types import FloatArray

log = logging.getLogger(__name__)

# Rounds of removing landmarks that drifted beyond max_depth within one update; the sweep that
# finds them covers this many landmarks per update on average (see _remove_far_landmarks).
_FAR_RETEST_ROUNDS = 3
_FAR_SWEEP_LANDMARKS = 500
# Update reports kept (`Isam2Backend.reports`); `Isam2Backend.stats` counts over the whole run.
_REPORTS_KEPT = 1000


class Isam2Backend(LoopClosureMixin):
    """iSAM2 smoother over keyframe poses and landmarks.

    Usage::

        backend = Isam2Backend(stereo_camera, BackendConfig())
        backend.add_keyframe(0, world_from_cam0, landmark_ids, stereo_measurements)
        report = backend.update()
        world_from_cam = backend.pose(0)
    """

    def __init__(self, camera: StereoCamera | PinholeCamera, config: BackendConfig | None = None):
        self.config = cfg = config or BackendConfig()
        if isinstance(camera, StereoCamera):
            self.stereo: StereoCamera | None = camera
            self.pinhole = camera.left
        else:
            if cfg.mode == "stereo":
                raise ValueError("stereo mode needs a StereoCamera; pass mode='mono' for a pinhole")
            self.stereo = None
            self.pinhole = camera
        if cfg.mode == "mono" and cfg.relinearize_skip > 1 and cfg.fixed_lag is not None:
            log.warning(
                "relinearize_skip=%d is ignored in monocular fixed-lag mode (GTSAM's fixed-lag "
                "smoother cannot relinearise only the new landmarks): relinearising every update",
                cfg.relinearize_skip,
            )
        self.factors = Factors(camera, cfg)
        self._qr_fallback = False
        self.solver = Solver(self.isam2_params, cfg.fixed_lag)
        self.kf_book = KeyframeBook()
        self.lm_book = LandmarkBook()
        self.culler = OutlierCuller(cfg, self.solver, self.lm_book, self.kf_book, self.factors)
        self._staged = Staged()
        self._stager = LandmarkStager(
            cfg,
            self.factors,
            self.stereo,
            self.lm_book,
            lambda: self._staged,
            self._landmark_guess,
            self._cached_pose,
            self._in_window,
            self.kf_book.clock,
            self.fixed_lag,
        )
        self._isam_updates = 0  # update() calls on the current solver
        self._young: deque[set[int]] = deque(maxlen=max(1, cfg.relinearize_skip))
        # Keyframe poses looked up while staging; the estimate only changes at update().
        self._pose_cache: dict[int, CachedPose] = {}
        self._scale_fixed = cfg.mode == "stereo"
        self._since_far_sweep = 0  # updates since the last sweep for drifted landmarks
        self.reports: deque[UpdateReport] = deque(maxlen=_REPORTS_KEPT)
        self.stats = BackendStats()
        self.loops = LoopCloser(self)  # loop factors, landmark fusion, aliases (`loops`)
        #: Landmarks whose only sighting waited in vain for a second keyframe (`take_culled`).
        self.culled: list[int] = []

    # ----------------------------------------------------------------- configuration
    def isam2_params(self) -> gtsam.ISAM2Params:
        """ISAM2Params built from the config."""
        return isam2_params(self.config, self._relinearize_skip, self.uses_qr)

    @property
    def uses_qr(self) -> bool:
        """The solver factorises with QR: configured, or switched to after a monocular
        Cholesky update met a numerically indeterminate system."""
        return self.config.factorization == "qr" or self._qr_fallback

    def use_qr(self) -> None:
        """Factorise with QR from the next solver (re)build on."""
        self._qr_fallback = True

    @property
    def _relinearize_skip(self) -> int:
        cfg = self.config
        return 1 if cfg.mode == "mono" and cfg.fixed_lag is not None else cfg.relinearize_skip

    @property
    def fixed_lag(self) -> bool:
        return self.config.fixed_lag is not None

    # ----------------------------------------------------------------- lookups
    def landmark_key(self, landmark_id: int) -> int:
        """The current variable key of a landmark."""
        return self.lm_book.key(landmark_id)

    def _pose_guess(self, kf_id: int) -> FloatArray | None:
        key = X(kf_id)
        if self._staged.values.exists(key):
            return matrix_from_pose3(self._staged.values.atPose3(key))
        if kf_id in self.kf_book.in_graph and self.solver.exists(key):
            return matrix_from_pose3(self.solver.pose(key))
        return self.kf_book.frozen.get(kf_id)

    def _landmark_guess(self, landmark_id: int) -> FloatArray | None:
        if landmark_id in self._staged.landmarks:
            return self._staged.landmarks[landmark_id]
        if landmark_id in self.lm_book.in_graph:
            return self.solver.point(self.lm_book.key(landmark_id))
        return None

    def known_position(self, landmark_id: int) -> FloatArray | None:
        """(3,) world position of a landmark in the solver, staged, or seen once and waiting
        for its second keyframe (at its keyframe's current pose), for refining a pose guess."""
        position = self._landmark_guess(landmark_id)
        first = self.lm_book.sightings.get(landmark_id)
        if position is not None or first is None:
            return position
        pose = self._pose_guess(first.kf_id)
        return None if pose is None else pose[:3, :3] @ first.cam_point + pose[:3, 3]

    def _in_window(self, kf_id: int) -> bool:
        if kf_id in self._staged.keyframes:
            return True
        return kf_id in self.kf_book.in_graph and self.solver.exists(X(kf_id))

    def _cached_pose(self, kf_id: int) -> CachedPose | None:
        """A keyframe's pose, cached until the next update (the estimate does not change in
        between)."""
        if kf_id not in self._pose_cache:
            pose = self._pose_guess(kf_id)
            if pose is None:
                return None
            key = X(kf_id)
            theta = self.solver.linearization_point() if self.solver.exists(key) else None
            at_theta = theta.atPose3(key) if theta is not None and theta.exists(key) else None
            self._pose_cache[kf_id] = CachedPose(pose, invert_se3(pose), at_theta)
        return self._pose_cache[kf_id]

    def clock_of_key(self, key: int) -> float:
        """The fixed-lag clock of a variable: its keyframe's, or the newest for a landmark."""
        clock = self.kf_book.clock
        if is_pose_key(key):
            return clock.get(keyframe_of(key), 0.0)
        return max(clock.values()) if clock else 0.0

    # ----------------------------------------------------------------- adding keyframes
    def add_keyframe(
        self,
        kf_id: int,
        world_from_cam_guess: np.ndarray,
        landmark_ids: np.ndarray | None = None,
        measurements: np.ndarray | None = None,
        *,
        mono_ids: np.ndarray | None = None,
        mono_uv: np.ndarray | None = None,
        landmark_guesses: dict[int, np.ndarray] | None = None,
        timestamp: float | None = None,
        odometry: np.ndarray | None = None,
    ) -> int:
        """Stage a keyframe and its observations; `update()` adds them to iSAM2.

        Args:
            kf_id: unique keyframe id (ints, increasing).
            world_from_cam_guess: (4, 4) initial pose guess.
            landmark_ids: (K,) int landmark ids of the stereo (or, in mono mode, monocular)
                measurements.
            measurements: (K, 3) (uL, uR, v) pixels in stereo mode, or (K, 2) (u, v) in mono mode.
            mono_ids, mono_uv: (J,) ids and (J, 2) left-image pixels of monocular observations of
                existing landmarks (stereo mode; e.g. points without a right-image match).
            landmark_guesses: optional world positions (3,) for landmarks new to the graph; stereo
                mode triangulates when absent.
            timestamp: seconds, checked to be finite and not decreasing. The fixed-lag window
                counts keyframes, not seconds.
            odometry: optional (4, 4) prev_kf_from_cam: ties this keyframe to the previous one,
                e.g. across a tracking loss.
        Returns:
            The number of observations accepted.
        Raises:
            ValueError: an id already added or not increasing, a landmark id outside
                [0, 2**56), wrongly shaped measurements or landmark guesses, a non-rigid or
                non-finite odometry, a timestamp that is not finite or goes back, or a first pose
                guess that is not a finite rigid transform (later ones fall back to the previous
                pose). Nothing is staged then.
        """
        cfg, kfs = self.config, self.kf_book
        kfs.check_id(kf_id)
        try:
            world_from_cam = check_se3(world_from_cam_guess, f"keyframe {kf_id} pose guess", 1e-4)
        except ValueError:
            prev = self._pose_guess(kfs.order[-1]) if kfs.order else None
            if prev is None:
                raise
            log.warning("keyframe %d: invalid pose guess, using the previous pose", kf_id)
            world_from_cam = prev
        ids, meas, extra_ids, extra_uv = checked_sightings(
            cfg.mode, landmark_ids, measurements, mono_ids, mono_uv
        )
        if odometry is not None:
            odometry = check_se3(odometry, f"keyframe {kf_id} odometry", 1e-4)
        guesses = checked_guesses(landmark_guesses)
        kfs.check_timestamp(kf_id, timestamp)  # last: it records the timestamp
        ids, meas, extra_ids, extra_uv, guesses = self.loops.aliased(
            ids, meas, extra_ids, extra_uv, guesses
        )
        if cfg.refine_pose_guess is not False:
            # Default (None): monocular guesses always, stereo ones only when they fit poorly.
            poor_only = cfg.refine_pose_guess is None and cfg.mode == "stereo"
            world_from_cam = self._refined_guess(
                world_from_cam, ids, meas, extra_ids, extra_uv, poor_only
            )
        return self._stage(kf_id, world_from_cam, ids, meas, extra_ids, extra_uv, guesses, odometry)

    def _refined_guess(
        self,
        world_from_cam: FloatArray,
        ids: NDArray[np.int64] | None,
        meas: FloatArray | None,
        mono_ids: NDArray[np.int64] | None,
        mono_uv: FloatArray | None,
        only_if_poor: bool,
    ) -> FloatArray:
        """The (4, 4) guess refined against the landmarks among the sightings that are solved
        or staged (those staged with an earlier keyframe of this update count too)."""
        stereo = self.config.mode == "stereo"
        points, rows = known_sightings(ids, meas, stereo, self._landmark_guess)
        more_points, more_rows = known_sightings(mono_ids, mono_uv, False, self._landmark_guess)
        camera = self.stereo if self.stereo is not None else self.pinhole
        order = self.kf_book.order
        previous = self._pose_guess(order[-1]) if order else None
        return refine_pose_guess(
            self.config,
            camera,
            world_from_cam,
            points + more_points,
            rows + more_rows,
            only_if_poor,
            previous,
        )

    def _stage(
        self,
        kf_id: int,
        world_from_cam: FloatArray,
        ids: NDArray[np.int64] | None,
        meas: FloatArray | None,
        extra_ids: NDArray[np.int64] | None,
        extra_uv: FloatArray | None,
        guesses: dict[int, FloatArray],
        odometry: FloatArray | None,
    ) -> int:
        """Stage the checked keyframe: its pose, its sightings' factors, and the ties that keep
        it determined (gauge prior, odometry, monocular scale). Returns the sightings accepted."""
        cfg, kfs, staged, stager = self.config, self.kf_book, self._staged, self._stager
        first = not kfs.order
        prev_id = kfs.order[-1] if kfs.order else None
        kfs.append(kf_id)
        staged.keyframes.append(kf_id)
        staged.values.insert(X(kf_id), pose3_from_matrix(world_from_cam))
        if first:
            staged.graph.add(self.factors.gauge_prior(kf_id, world_from_cam))
        cam_from_world = invert_se3(world_from_cam)
        accepted = 0
        stager.constraining = 0
        self.culled.extend(self.lm_book.forget_sightings(cfg.confirm_window))
        if ids is not None and meas is not None:
            add = stager.add_stereo if cfg.mode == "stereo" else stager.add_mono
            accepted += add(kf_id, cam_from_world, ids, meas, guesses)
        if extra_ids is not None and extra_uv is not None:
            accepted += stager.add_mono(kf_id, cam_from_world, extra_ids, extra_uv, guesses)
        kfs.links[kf_id] = stager.constraining
        if prev_id is not None:
            rel = odometry
            if rel is None and stager.constraining < cfg.min_pose_observations:
                prev_pose = self._pose_guess(prev_id)
                if prev_pose is not None:
                    rel = invert_se3(prev_pose) @ world_from_cam
                    log.info(
                        "keyframe %d: %d observations of known landmarks, adding an odometry "
                        "factor",
                        kf_id,
                        stager.constraining,
                    )
            linked = prev_id in kfs.in_graph or prev_id in staged.keyframes
            if rel is not None and linked and self._in_window(prev_id):
                tie = self.factors.odometry(
                    X(prev_id), X(kf_id), pose3_from_matrix(rel), robust=odometry is not None
                )
                staged.graph.add(tie)
        if not self._scale_fixed and prev_id is not None:
            p0 = self._pose_guess(kfs.order[0])
            dist = float(np.linalg.norm(world_from_cam[:3, 3] - p0[:3, 3])) if p0 is not None else 0
            if dist > 1e-6 and self._in_window(kfs.order[0]):
                staged.graph.add(self.factors.scale_range(kfs.order[0], kf_id, dist))
                self._scale_fixed = True
        return accepted

    def shift_disparities(self, shift: float) -> int:
        """Stage every stereo factor in the solver again with uR - `shift` px (a new disparity
        offset of the front end); returns how many (see `vslam.backend.recalibrate`)."""
        if self.stereo is not None:
            self.lm_book.shift_sightings(shift, self.stereo)
        return shift_disparities(self, self._staged.graph, shift)

    # ----------------------------------------------------------------- solving
    def update(self) -> UpdateReport:
        """Add everything staged since the last update to iSAM2 and solve incrementally."""
        t0 = time.perf_counter()
        self._pose_cache.clear()
        staged, self._staged = self._staged, Staged()
        graph, values = staged.graph, staged.values
        kfs = tuple(staged.keyframes)
        new_landmarks = dict(staged.landmarks)
        graph, loop = self.loops.take(graph, values, new_landmarks, staged.covisible)
        if loop.loop_factors or loop.fusion.fused:
            self.culler.hold(self.config.loop_settle_solves)
        recovered = False
        lag = self.config.fixed_lag
        marginalized = freeze_leaving_window(self.solver, self.kf_book, self.lm_book, kfs, lag)
        try:
            result = self._solve(graph, values, kfs, staged.covisible)
            for _ in range(self.config.extra_iterations):
                result = self._solve_again()
            if self.culler.ties.size():
                # Keyframes the outlier test cut loose are free until their ties go in: apply
                # the ties and those removals now (rare), not at the next update.
                self._solve_again()
        except SolverError as exc:
            result = self._rebuild(graph, values, kfs, new_landmarks, exc)
            recovered = True
        self.kf_book.in_graph.update(kfs)
        key = self.lm_book.key
        self.lm_book.in_graph.update(k for k in new_landmarks if self.solver.exists(key(k)))
        self._since_far_sweep += 1
        if recovered or self._since_far_sweep * _FAR_SWEEP_LANDMARKS >= len(self.lm_book.in_graph):
            recovered |= self._remove_far_landmarks(new_landmarks)
        err_before = err_after = None
        if self.config.evaluate_error:
            before, after = result.getErrorBefore(), result.getErrorAfter()
            err_before = float(before) if before is not None else None
            err_after = float(after) if after is not None else None
        report = UpdateReport(
            keyframe_ids=kfs,
            new_factors=graph.size(),
            new_landmarks=len(new_landmarks),
            gated=staged.gated,
            variables_reeliminated=result.getVariablesReeliminated(),
            variables_relinearized=result.getVariablesRelinearized(),
            cliques=result.getCliques(),
            error_before=err_before,
            error_after=err_after,
            marginalized=marginalized,
            recovered=recovered,
            duration_ms=(time.perf_counter() - t0) * 1e3,
            loop_factors=loop.loop_factors,
            fused_landmarks=loop.fusion.fused,
        )
        self.record(report)
        self._pose_cache.clear()
        return report

    def record(self, report: UpdateReport) -> None:
        """Keep an update's report and count it in `stats`."""
        self.reports.append(report)
        self.stats.add(report)

    def has_staged(self) -> bool:
        """Whether keyframes, factors or fusions wait for the next update()."""
        staged = self._staged
        return bool(staged.keyframes or staged.graph.size() or self.loops.pending)

    def _solve_again(self, force_relinearize: bool = False) -> gtsam.ISAM2Result:
        """A solve with no new factors (pending removals and ties still go in)."""
        return self._solve(
            gtsam.NonlinearFactorGraph(), gtsam.Values(), (), set(), force_relinearize
        )

    def _solve(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        kfs: tuple[int, ...],
        covisible: set[int],
        force_relinearize: bool = False,
    ) -> gtsam.ISAM2Result:
        """One solver update with the pending removals and ties, then the outlier test."""
        removals = self.culler.take_removals()
        if self.culler.ties.size():
            # The odometry ties that keep keyframes on the map go in with the removals that
            # would cut them loose, whichever update (or optimize_more) applies those.
            combined = gtsam.NonlinearFactorGraph()
            combined.push_back(graph)
            combined.push_back(self.culler.ties)
            graph, self.culler.ties = combined, gtsam.NonlinearFactorGraph()
        if not self.fixed_lag:
            no_relin = None
            skip = self._relinearize_skip
            self._isam_updates += 1
            if self.config.mode == "mono" and skip > 1 and not force_relinearize:
                self._young.append(set(values.keys()))
                if self._isam_updates % skip:
                    # Between the relinearising updates, still relinearise what entered in the
                    # last `skip` updates: a new monocular landmark's depth is poorly known.
                    young = set().union(*self._young)
                    no_relin = gtsam.KeyList()
                    for key in self._solver_keys():
                        if key not in young:
                            no_relin.push_back(key)
                    force_relinearize = True
            result = self.solver.update(
                graph,
                values,
                removals,
                groups=self.pose_groups(kfs, covisible),
                no_relinearize=no_relin,
                force_relinearize=force_relinearize,
            )
        else:
            stamps: dict[int, float] = {X(k): self.kf_book.clock[k] for k in kfs}
            later: dict[int, float] = {}
            for lid, stamp in self.lm_book.stamp.items():
                key = self.lm_book.key(lid)
                if values.exists(key) or self.solver.exists(key):
                    stamps[key] = stamp
                else:
                    # A landmark staged for an update still to come (optimize_more between
                    # add_keyframe and update): GTSAM refuses a stamp without a value.
                    later[lid] = stamp
            self.lm_book.stamp = later
            result = self.solver.update(graph, values, removals, stamps=stamps)
        self.culler.solves += 1
        fresh = self.culler.queue(graph, result) if graph.size() else []
        self.culler.schedule(fresh, covisible.union(kfs))
        return result

    def _solver_keys(self) -> list[int]:
        """Keys of the keyframes and landmarks in the solver (as of the last update)."""
        keys = [X(k) for k in self.kf_book.in_graph]
        keys.extend(self.lm_book.key(lid) for lid in self.lm_book.in_graph)
        return keys

    def _rebuild(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        kfs: tuple[int, ...],
        new_landmarks: dict[int, FloatArray],
        exc: SolverError,
    ) -> gtsam.ISAM2Result:
        result = recovery.rebuild(self, graph, values, kfs, new_landmarks, exc)
        self._isam_updates = 1  # the rebuild's update
        return result

    def _remove_far_landmarks(self, new_landmarks: dict[int, FloatArray]) -> bool:
        """Test the measurements of landmarks that drifted beyond `max_depth` and apply the
        removals at once (up to `_FAR_RETEST_ROUNDS` solves), so that the estimate the caller
        gets does not hold them. Returns whether a solve needed a rebuild.

        The sweep looks at every landmark, so update() runs it every update only while the map
        has at most `_FAR_SWEEP_LANDMARKS` of them, proportionally less often beyond, and after
        every rebuild.
        """
        self._since_far_sweep = 0
        recovered = False
        for _ in range(_FAR_RETEST_ROUNDS):
            whole, partial = self.culler.far_landmarks()
            if not whole and not partial:
                break
            pending = len(self.culler.removals)
            self.culler.schedule([], extra=partial, drop=whole)
            if len(self.culler.removals) == pending:
                break  # every such landmark keeps measurements that fit it
            try:
                self._solve_again()
            except SolverError as exc:
                empty, no_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
                self._rebuild(empty, no_values, (), new_landmarks, exc)
                recovered = True
        return recovered

    def pose_groups(
        self, kfs: tuple[int, ...], covisible: set[int], present: set[int] | None = None
    ) -> gtsam.KeyGroupMap:
        """iSAM2's constrained ordering for an update adding `kfs` (see `graph.pose_groups`)."""
        return pose_groups(self.kf_book.in_graph, kfs, covisible, present)

    def optimize_more(self, iterations: int = 3) -> None:
        """Run extra iSAM2 iterations with no new factors, relinearising whatever moved more than
        the threshold regardless of `relinearize_skip` (converges the estimate). An iteration that
        meets an indeterminate system rebuilds the graph as `update()` does."""
        self._pose_cache.clear()
        for _ in range(iterations):
            try:
                self._solve_again(force_relinearize=True)
            except SolverError as exc:
                self._rebuild(gtsam.NonlinearFactorGraph(), gtsam.Values(), (), {}, exc)
        self._remove_far_landmarks({})

    # ----------------------------------------------------------------- results
    @property
    def keyframe_ids(self) -> list[int]:
        """Ids of every keyframe that reached the graph, in order."""
        return self.kf_book.ids

    def pose(self, kf_id: int) -> FloatArray:
        """(4, 4) current world_from_cam estimate of a keyframe."""
        if kf_id in self.kf_book.in_graph and self.solver.exists(X(kf_id)):
            return matrix_from_pose3(self.solver.pose(X(kf_id)))
        if kf_id in self.kf_book.frozen:
            return self.kf_book.frozen[kf_id]
        raise KeyError(f"keyframe {kf_id} is not in the back end")

    def poses(self) -> dict[int, FloatArray]:
        """Every keyframe's world_from_cam (4, 4) estimate (marginalised: last value)."""
        out = dict(self.kf_book.frozen)
        if self.kf_book.in_graph:
            est = self.solver.estimate()
            for k in self.kf_book.in_graph:
                if est.exists(X(k)):
                    out[k] = matrix_from_pose3(est.atPose3(X(k)))
        return dict(sorted(out.items()))

    def recent_poses(self, count: int) -> dict[int, FloatArray]:
        """world_from_cam of the last `count` keyframes still in the solver."""
        recent = [k for k in self.kf_book.order if k in self.kf_book.in_graph][-count:]
        return {k: matrix_from_pose3(self.solver.pose(X(k))) for k in recent}

    def landmarks(self) -> tuple[NDArray[np.int64], FloatArray]:
        """(L,) landmark ids and (L, 3) world positions, metres."""
        book = self.lm_book
        out = dict(book.frozen)
        if book.in_graph:
            est = self.solver.estimate()
            for lid in book.in_graph:
                key = book.key(lid)
                if est.exists(key):
                    out[lid] = np.asarray(est.atPoint3(key))
        ids = np.array(sorted(out), dtype=np.int64)
        pts = np.array([out[i] for i in ids.tolist()], dtype=np.float64).reshape(-1, 3)
        return ids, pts

    def landmark_positions(self, ids: np.ndarray) -> dict[int, FloatArray]:
        """World positions (3,) of the requested landmarks that exist: in the solver, frozen
        out of the window, or seen once and waiting for a second keyframe (where that one
        keyframe triangulated it)."""
        book = self.lm_book
        out: dict[int, FloatArray] = {}
        for lid in np.asarray(ids, dtype=np.int64).tolist():
            if lid in book.in_graph:
                out[lid] = self.solver.point(book.key(lid))
            elif lid in book.frozen:
                out[lid] = book.frozen[lid]
            elif lid in book.sightings:
                position = self.known_position(lid)
                if position is not None:
                    out[lid] = position
        return out

    def take_culled(self) -> list[int]:
        """The landmarks culled since the last call: seen by one keyframe, and not by the
        `confirm_window` keyframes after it (they never entered the graph)."""
        culled, self.culled = self.culled, []
        return culled

    def marginal_covariance(self, kf_id: int) -> FloatArray:
        """(6, 6) marginal covariance of a keyframe pose in GTSAM's Pose3 tangent space.

        Order (rx, ry, rz, tx, ty, tz): rad and metres, expressed in the camera (body) frame.

        Raises:
            KeyError: the keyframe is not in the solver (never added, or out of the window).
            UndeterminedPoseError: the factors leave the pose free, so no finite covariance.
        """
        if kf_id not in self.kf_book.in_graph or not self.solver.exists(X(kf_id)):
            raise KeyError(f"keyframe {kf_id} is not (or no longer) in the solver")
        cov = self.solver.marginal_covariance(X(kf_id))
        if not np.isfinite(cov).all():
            # QR does not check pivots: a pose that its factors leave free gets NaN here.
            raise UndeterminedPoseError(
                f"keyframe {kf_id}: the current factors do not determine its pose (its marginal "
                "covariance is not finite); a later update may tie it to the map"
            )
        return cov

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """A copy of the factor graph held by the solver (null slots dropped)."""
        return self.solver.factors_copy()

    def estimate(self) -> gtsam.Values:
        """The full current iSAM2 estimate as gtsam.Values."""
        return self.solver.estimate()

    def linearization_point(self) -> gtsam.Values:
        return self.solver.linearization_point()

    @property
    def dropped_landmarks(self) -> int:
        """Landmarks the outlier test removed whole."""
        return self.lm_book.dropped

    @property
    def num_landmarks(self) -> int:
        return len(self.lm_book.in_graph) + len(self.lm_book.frozen)

    @property
    def num_keyframes(self) -> int:
        return len(self.kf_book.in_graph) + len(self.kf_book.frozen)
