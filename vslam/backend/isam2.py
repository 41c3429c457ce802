"""Incremental bundle adjustment with GTSAM's iSAM2.

Keyframe poses are `world_from_cam` variables X(k); landmarks are Point3 variables L(j) in the
world frame. Stereo keyframes give `GenericStereoFactor3D`s, monocular ones
`GenericProjectionFactorCal3_S2`s, all with a robust kernel. Everything that could make the linear
system indeterminate is gated before it reaches the graph; if GTSAM still throws, the graph is
rebuilt without the offending variable and the map is kept.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections import deque
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from vslam.backend.config import BackendConfig
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.gtsam_adapter import (
    cal3_s2,
    cal3_s2_stereo,
    matrix_from_pose3,
    pose3_from_matrix,
)
from vslam.geometry.resection import refine_pose, stereo_residuals
from vslam.geometry.se3 import FloatArray, check_se3, invert_se3

log = logging.getLogger(__name__)

_INDETERMINATE_RE = re.compile(r"Symbol: ([a-zA-Z])(\d+)")


@dataclass(frozen=True)
class UpdateReport:
    """What one `update()` did.

    Attributes:
        keyframe_ids: keyframes added in this update.
        new_factors: factors added.
        new_landmarks: landmark variables created.
        gated: observations rejected before reaching the graph (bad disparity, behind the camera,
            non-finite, too far from the current estimate).
        variables_reeliminated: iSAM2 variables re-eliminated (the part of the Bayes tree redone).
        variables_relinearized: iSAM2 variables relinearised.
        cliques: cliques in the Bayes tree after the update.
        error_before, error_after: nonlinear error of the affected part (None unless
            `config.evaluate_error`).
        marginalized: variables marginalised out by the fixed-lag window.
        recovered: an exception from GTSAM was caught and the graph rebuilt.
        duration_ms: wall time of the update, milliseconds.
    """

    keyframe_ids: tuple[int, ...]
    new_factors: int
    new_landmarks: int
    gated: int
    variables_reeliminated: int
    variables_relinearized: int
    cliques: int
    error_before: float | None
    error_after: float | None
    marginalized: int
    recovered: bool
    duration_ms: float


# A Gauss-Newton step larger than this (metres or radians) in any variable is a free direction
# that QR solved (see Isam2Backend._check_qr_solution), not a correction.
_QR_MAX_STEP = 1e6
# Recovery level from which every landmark gets a weak prior too (the levels run to 39).
_LAST_RESORT_LEVEL = 30
# Solves after which a landmark's only stereo measurement is tested again.
_LONE_RECHECK_SOLVES = 5
# Rounds of removing landmarks that drifted beyond max_depth, within one update; the sweep that
# finds them covers this many landmarks per update on average (see _remove_far_landmarks).
_FAR_RETEST_ROUNDS = 3
_FAR_SWEEP_LANDMARKS = 500
# A keyframe that moves more than this since its measurements were tested has them tested again.
_RETEST_MOVE_M = 0.25
_RETEST_MOVE_RAD = 0.05


class UndeterminedPoseError(RuntimeError):
    """A keyframe pose that the factors in the solver do not determine."""


_MEASUREMENT_FACTORS = (gtsam.GenericStereoFactor3D, gtsam.GenericProjectionFactorCal3_S2)


def _loose_keyframes(
    factors: list[gtsam.NonlinearFactor], keyframes: list[int], min_shared: int
) -> list[tuple[int, int]]:
    """Groups of keyframes that `factors` leave without a link to the gauge, and where to tie
    each: a list of (first keyframe of the group, keyframe to tie it to).

    Two keyframes are linked when they share at least `min_shared` landmarks or a factor
    (odometry, prior, marginal); priors and fixed-lag marginals anchor the keyframes they hold.
    A group is tied to the last anchored keyframe before it (else the first one after it); the
    groups after it may then use it. Empty when nothing is anchored at all.

    Args:
        factors: the factor graph's factors.
        keyframes: (K,) keyframe ids in the graph, in the order they were added.
        min_shared: landmarks two keyframes must share to be linked.
    """
    kf_index = {X(k): i for i, k in enumerate(keyframes)}
    n = len(kf_index)
    lm_index: dict[int, int] = {}
    rows: list[int] = []
    cols: list[int] = []
    links: list[tuple[int, int]] = []
    anchored: set[int] = set()
    for factor in factors:
        keys = factor.keys()
        poses = [kf_index[k] for k in keys if k in kf_index]
        if not poses:
            continue
        if isinstance(factor, _MEASUREMENT_FACTORS):
            rows.append(poses[0])
            cols.append(lm_index.setdefault(keys[1], len(lm_index)))
            continue
        links.extend((poses[0], p) for p in poses[1:])
        if not isinstance(factor, gtsam.BetweenFactorPose3):
            anchored.update(poses)  # the gauge prior, or a marginal of the past
    if n == 0 or not anchored:
        return []
    incidence = coo_matrix(
        (np.ones(len(rows)), (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))),
        shape=(n, len(lm_index)),
    ).tocsr()
    shared = (incidence @ incidence.T).tocoo()
    keep = (shared.data >= min_shared) & (shared.row != shared.col)
    a = np.concatenate([shared.row[keep], [i for i, _ in links]]).astype(np.int64)
    b = np.concatenate([shared.col[keep], [j for _, j in links]]).astype(np.int64)
    _, label = connected_components(
        coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False
    )
    good = {int(label[i]) for i in anchored}
    ties = []
    for pos, k in enumerate(keyframes):
        group = int(label[pos])
        if group in good:
            continue
        before = [j for j in range(pos) if int(label[j]) in good]
        after = [j for j in range(pos + 1, n) if int(label[j]) in good]
        ties.append((k, keyframes[before[-1] if before else after[0]]))
        good.add(group)
    return ties


_Queued = tuple[int, int, gtsam.NonlinearFactor]  # (solve count when added, slot, factor)


def _values_of(keys: set[int], theta: gtsam.Values, values: gtsam.Values) -> gtsam.Values:
    """The poses and points of `keys`, from `theta` where it has them, else from `values`."""
    out = gtsam.Values()
    for key in keys:
        src = theta if theta.exists(key) else values
        if gtsam.Symbol(key).chr() == ord("x"):
            out.insert(key, src.atPose3(key))
        else:
            out.insert(key, src.atPoint3(key))
    return out


def _spread_deg(directions: FloatArray) -> float:
    """Largest angle (degrees) between any two of the (V, 3) directions."""
    unit = directions / (np.linalg.norm(directions, axis=1, keepdims=True) + 1e-12)
    return math.degrees(math.acos(float(np.clip((unit @ unit.T).min(), -1.0, 1.0))))


@dataclass
class _MonoTrack:
    """Monocular observations of a landmark not yet in the graph."""

    views: list[tuple[int, FloatArray]] = field(default_factory=list)
    guess: FloatArray | None = None


class Isam2Backend:
    """iSAM2 smoother over keyframe poses and landmarks.

    Usage::

        backend = Isam2Backend(stereo_camera, BackendConfig())
        backend.add_keyframe(0, world_from_cam0, landmark_ids, stereo_measurements)
        report = backend.update()
        world_from_cam = backend.pose(0)
    """

    def __init__(self, camera: StereoCamera | PinholeCamera, config: BackendConfig | None = None):
        self.config = config or BackendConfig()
        cfg = self.config
        if isinstance(camera, StereoCamera):
            self.stereo: StereoCamera | None = camera
            self.pinhole = camera.left
        else:
            if cfg.mode == "stereo":
                raise ValueError("stereo mode needs a StereoCamera; pass mode='mono' for a pinhole")
            self.stereo = None
            self.pinhole = camera
        self._K_stereo = cal3_s2_stereo(self.stereo) if self.stereo is not None else None
        self._K_mono = cal3_s2(self.pinhole)
        sigma = cfg.pixel_sigma
        self._stereo_noise = self._robust(gtsam.noiseModel.Isotropic.Sigma(3, sigma))
        self._mono_noise = self._robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma))
        if cfg.mode == "mono" and cfg.relinearize_skip > 1 and cfg.fixed_lag is not None:
            log.warning(
                "relinearize_skip=%d is ignored in monocular fixed-lag mode (GTSAM's fixed-lag "
                "smoother cannot relinearise only the new landmarks; see "
                "BackendConfig.relinearize_skip): relinearising every update",
                cfg.relinearize_skip,
            )
        self._qr_fallback = False
        self._isam = self._make_solver()
        self._isam_updates = 0  # update() calls on the current solver
        self._young: deque[set[int]] = deque(maxlen=max(1, cfg.relinearize_skip))
        self._pending_graph = gtsam.NonlinearFactorGraph()
        # Odometry ties for keyframes that pending removals would cut loose (see
        # _tie_loose_keyframes); applied with those removals.
        self._pending_ties = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_kfs: list[int] = []
        self._pending_landmarks: dict[int, FloatArray] = {}
        self._pending_gated = 0
        self._kf_order: list[int] = []
        self._kf_stamp: dict[int, float] = {}  # the fixed-lag clock: keyframe ordinal
        self._last_timestamp = -math.inf
        self._kf_in_graph: set[int] = set()
        self._lm_in_graph: set[int] = set()
        self._landmark_stamp: dict[int, float] = {}
        self._frozen_poses: dict[int, FloatArray] = {}
        self._frozen_landmarks: dict[int, FloatArray] = {}
        self._lm_generation: dict[int, int] = {}
        self._mono_tracks: dict[int, _MonoTrack] = {}
        # Keyframe poses looked up while staging; the estimate only changes at update().
        self._pose_cache: dict[int, tuple[FloatArray, FloatArray, gtsam.Pose3 | None]] = {}
        self._scale_fixed = cfg.mode == "stereo"
        self._constraining = 0
        # Per keyframe: measurements of already known landmarks when it was added (its links to
        # the map), and how many of its measurements the outlier test has removed since.
        self._kf_links: dict[int, int] = {}
        self._kf_removed: dict[int, int] = {}
        self._pending_removals: list[int] = []
        # Measurements waiting for their chi-square test, stereo and monocular (the delays
        # differ): (solve count when added, slot, factor).
        self._cull_queues: tuple[deque[_Queued], deque[_Queued]] = (deque(), deque())
        # Stereo measurements that passed their test as their landmark's only one, tested again
        # once the estimate has settled (see _schedule_outlier_removal).
        self._recheck: deque[_Queued] = deque()
        self._tested_pose: dict[int, gtsam.Pose3] = {}  # keyframe pose when last tested
        self._solves = 0
        self._lm_stereo_count: dict[int, int] = {}
        self._lm_mono_count: dict[int, int] = {}
        # Full smoothing only: keyframes that observe each landmark, and the keyframes covisible
        # with the ones staged for the next update (both only steer iSAM2's ordering).
        self._lm_observers: dict[int, list[int]] = {}
        self._pending_covisible: set[int] = set()
        self.reports: list[UpdateReport] = []
        self.dropped_landmarks = 0  # monocular landmarks removed by the outlier test
        self._since_far_sweep = 0  # updates since the last sweep for drifted landmarks
        self.far_tested = 0  # landmarks that sweep found beyond max_depth (tested again)

    # ----------------------------------------------------------------- construction helpers
    def _robust(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        cfg = self.config
        k = cfg.robust_k
        kernels = {
            "huber": gtsam.noiseModel.mEstimator.Huber,
            "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
            "tukey": gtsam.noiseModel.mEstimator.Tukey,
        }
        if cfg.robust == "none":
            return base
        return gtsam.noiseModel.Robust.Create(kernels[cfg.robust].Create(k), base)

    def isam2_params(self) -> gtsam.ISAM2Params:
        """ISAM2Params built from the config."""
        cfg = self.config
        params = gtsam.ISAM2Params()
        if cfg.relinearize_threshold is not None:
            params.setRelinearizeThreshold(cfg.relinearize_threshold)
        else:
            # Per variable type (the first character of the key), per tangent dimension.
            thresholds = gtsam.ISAM2ThresholdMap()
            pose = [cfg.relinearize_rotation] * 3 + [cfg.relinearize_translation] * 3
            thresholds.insert(("x", np.array(pose)))
            thresholds.insert(("l", np.full(3, cfg.relinearize_landmark)))
            params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = self._relinearize_skip
        params.setFactorization("QR" if self.uses_qr else "CHOLESKY")
        if cfg.optimizer == "dogleg":
            params.setOptimizationParams(gtsam.ISAM2DoglegParams())
        else:
            params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams())
        params.evaluateNonlinearError = cfg.evaluate_error
        # Reuse the slots of removed factors (fixed-lag marginalisation and outlier culling remove
        # factors); otherwise the factor array, and the work that scans it, grows without bound.
        params.findUnusedFactorSlots = True
        params.enablePartialRelinearizationCheck = cfg.partial_relinearization_check
        return params

    @property
    def uses_qr(self) -> bool:
        """The solver factorises with QR: configured, or switched to after a monocular
        Cholesky update met a numerically indeterminate system."""
        return self.config.factorization == "qr" or self._qr_fallback

    @property
    def _relinearize_skip(self) -> int:
        cfg = self.config
        return 1 if cfg.mode == "mono" and cfg.fixed_lag is not None else cfg.relinearize_skip

    def _solver_keys(self) -> list[int]:
        """Keys of the keyframes and landmarks in the solver (as of the last update)."""
        keys = [X(k) for k in self._kf_in_graph]
        keys.extend(self._lkey(lid) for lid in self._lm_in_graph)
        return keys

    def _make_solver(self) -> gtsam.ISAM2 | gtsam.IncrementalFixedLagSmoother:
        if self.config.fixed_lag is None:
            return gtsam.ISAM2(self.isam2_params())
        return gtsam.IncrementalFixedLagSmoother(float(self.config.fixed_lag), self.isam2_params())

    @property
    def fixed_lag(self) -> bool:
        return self.config.fixed_lag is not None

    def _isam2(self) -> gtsam.ISAM2:
        return self._isam.getISAM2() if self.fixed_lag else self._isam

    # ----------------------------------------------------------------- keys and lookups
    def _lkey(self, landmark_id: int) -> int:
        return L(landmark_id * 64 + self._lm_generation.get(landmark_id, 0))

    def _landmark_id(self, key: int) -> int | None:
        """The landmark id whose current variable is `key`; None for a stale generation."""
        lid = int(gtsam.Symbol(key).index()) // 64
        return lid if key == self._lkey(lid) else None

    def _in_solver(self, key: int) -> bool:
        return bool(self._isam2().valueExists(key))

    def _pose_guess(self, kf_id: int) -> FloatArray | None:
        key = X(kf_id)
        if self._pending_values.exists(key):
            return matrix_from_pose3(self._pending_values.atPose3(key))
        if kf_id in self._kf_in_graph and self._in_solver(key):
            return matrix_from_pose3(self._isam.calculateEstimatePose3(key))
        return self._frozen_poses.get(kf_id)

    def _landmark_guess(self, landmark_id: int) -> FloatArray | None:
        if landmark_id in self._pending_landmarks:
            return self._pending_landmarks[landmark_id]
        if landmark_id in self._lm_in_graph:
            return np.asarray(self._isam.calculateEstimatePoint3(self._lkey(landmark_id)))
        return None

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
            ValueError: an id already added or not increasing, wrongly shaped measurements or
                landmark guesses, a non-rigid or non-finite odometry, a timestamp that is not
                finite or goes back, or a first pose guess that is not a finite rigid transform
                (later ones fall back to the previous pose). Nothing is staged then.
        """
        if kf_id in self._kf_stamp:
            raise ValueError(f"keyframe {kf_id} was already added")
        if self._kf_order and kf_id <= self._kf_order[-1]:
            raise ValueError(f"keyframe ids must increase: {kf_id} after {self._kf_order[-1]}")
        try:
            world_from_cam = check_se3(world_from_cam_guess, f"keyframe {kf_id} pose guess", 1e-4)
        except ValueError:
            prev = self._pose_guess(self._kf_order[-1]) if self._kf_order else None
            if prev is None:
                raise
            log.warning("keyframe %d: invalid pose guess, using the previous pose", kf_id)
            world_from_cam = prev
        cfg = self.config
        ids = meas = extra_ids = extra_uv = None
        if landmark_ids is not None and measurements is not None:
            ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
            meas = np.asarray(measurements, dtype=np.float64)
            width = 3 if cfg.mode == "stereo" else 2
            if meas.shape != (len(ids), width):
                raise ValueError(f"{cfg.mode} measurements must be (K, {width}), got {meas.shape}")
        if mono_ids is not None and mono_uv is not None:
            extra_ids = np.asarray(mono_ids, dtype=np.int64).reshape(-1)
            extra_uv = np.asarray(mono_uv, dtype=np.float64)
            if extra_uv.shape != (len(extra_ids), 2):
                raise ValueError(f"mono_uv must be (J, 2), got {extra_uv.shape}")
        if odometry is not None:
            odometry = check_se3(odometry, f"keyframe {kf_id} odometry", 1e-4)
        if timestamp is not None:
            stamp = float(timestamp)
            if not math.isfinite(stamp) or stamp < self._last_timestamp:
                raise ValueError(
                    f"keyframe {kf_id} timestamp {timestamp} must be finite and not before the "
                    f"previous keyframe's ({self._last_timestamp})"
                )
            self._last_timestamp = stamp
        guesses: dict[int, FloatArray] = {}
        for lid, guess in (landmark_guesses or {}).items():
            point = np.asarray(guess, dtype=np.float64)
            if point.size != 3:
                raise ValueError(
                    f"landmark_guesses[{lid}] must be a 3-vector (m, world frame), "
                    f"got shape {point.shape}"
                )
            if np.isfinite(point).all():  # a non-finite guess counts as none
                guesses[int(lid)] = point.reshape(3)
        refine = cfg.refine_pose_guess
        if refine or (refine is None and cfg.mode == "mono"):
            world_from_cam = self._refine_pose_guess(world_from_cam, ids, meas, extra_ids, extra_uv)
        first = not self._kf_order
        prev_id = self._kf_order[-1] if self._kf_order else None
        self._kf_order.append(kf_id)
        # The fixed-lag smoother's clock counts keyframes: its window is `fixed_lag` keyframes
        # whatever the timestamps. (With the pipeline's timestamps in seconds, a 10-keyframe
        # window used to hold all 17 keyframes of kitti_seqA's 4.8 s.)
        self._kf_stamp[kf_id] = float(len(self._kf_order) - 1)
        self._pending_kfs.append(kf_id)
        self._pending_values.insert(X(kf_id), pose3_from_matrix(world_from_cam))
        if first:
            sigmas = np.array([cfg.prior_rot_sigma] * 3 + [cfg.prior_trans_sigma] * 3)
            self._pending_graph.add(
                gtsam.PriorFactorPose3(
                    X(kf_id),
                    pose3_from_matrix(world_from_cam),
                    gtsam.noiseModel.Diagonal.Sigmas(sigmas),
                )
            )
        cam_from_world = invert_se3(world_from_cam)
        accepted = 0
        self._constraining = 0
        if ids is not None and meas is not None:
            add = self._add_stereo if cfg.mode == "stereo" else self._add_mono
            accepted += add(kf_id, cam_from_world, ids, meas, guesses)
        if extra_ids is not None and extra_uv is not None:
            accepted += self._add_mono(kf_id, cam_from_world, extra_ids, extra_uv, guesses)
        self._kf_links[kf_id] = self._constraining
        if prev_id is not None:
            rel = None
            if odometry is not None:
                rel = np.asarray(odometry, dtype=np.float64)
            elif self._constraining < cfg.min_pose_observations:
                prev_pose = self._pose_guess(prev_id)
                if prev_pose is not None:
                    rel = invert_se3(prev_pose) @ world_from_cam
                    log.info(
                        "keyframe %d: %d observations of known landmarks, adding an odometry "
                        "factor",
                        kf_id,
                        self._constraining,
                    )
            if rel is not None and (prev_id in self._kf_in_graph or prev_id in self._pending_kfs):
                if self._in_window(prev_id):
                    sig = np.array([cfg.odometry_rot_sigma] * 3 + [cfg.odometry_trans_sigma] * 3)
                    self._pending_graph.add(
                        gtsam.BetweenFactorPose3(
                            X(prev_id),
                            X(kf_id),
                            pose3_from_matrix(rel),
                            gtsam.noiseModel.Diagonal.Sigmas(sig),
                        )
                    )
        if not self._scale_fixed and prev_id is not None:
            p0 = self._pose_guess(self._kf_order[0])
            dist = float(np.linalg.norm(world_from_cam[:3, 3] - p0[:3, 3])) if p0 is not None else 0
            if dist > 1e-6 and self._in_window(self._kf_order[0]):
                self._pending_graph.add(
                    gtsam.RangeFactorPose3(
                        X(self._kf_order[0]),
                        X(kf_id),
                        dist,
                        gtsam.noiseModel.Isotropic.Sigma(1, cfg.scale_prior_sigma),
                    )
                )
                self._scale_fixed = True
        return accepted

    def _refine_pose_guess(
        self,
        world_from_cam: FloatArray,
        ids: NDArray[np.int64] | None,
        meas: FloatArray | None,
        mono_ids: NDArray[np.int64] | None,
        mono_uv: FloatArray | None,
    ) -> FloatArray:
        """The pose guess refined against the landmarks already solved (pose-only, robust),
        or the guess itself when too few are seen or the refinement does not lower the cost.

        `ids`/`meas` are add_keyframe's checked (K,) ids and (K, 3) or (K, 2) measurements,
        `mono_ids`/`mono_uv` its (J,) ids and (J, 2) pixels."""
        cfg = self.config
        points: list[FloatArray] = []
        rows: list[tuple[float, float, float]] = []

        def collect(
            id_arr: NDArray[np.int64] | None, z_arr: FloatArray | None, stereo_rows: bool
        ) -> None:
            if id_arr is None or z_arr is None:
                return
            for lid, z in zip(id_arr.tolist(), z_arr, strict=True):
                if lid not in self._lm_in_graph or not np.isfinite(z).all():
                    continue
                pos = self._landmark_guess(lid)
                if pos is None:
                    continue
                points.append(pos)
                rows.append((z[0], z[1], z[2]) if stereo_rows else (z[0], np.nan, z[1]))

        collect(ids, meas, cfg.mode == "stereo")
        collect(mono_ids, mono_uv, False)
        if len(points) < max(10, cfg.min_pose_observations):
            return world_from_cam
        pts, meas3 = np.asarray(points), np.asarray(rows)
        camera = self.stereo if self.stereo is not None else StereoCamera(self.pinhole, 1.0)
        delta = cfg.robust_k * cfg.pixel_sigma

        def score(pose: FloatArray) -> tuple[float, int]:
            """Huber cost and inlier count (every residual within 3 deltas) of `pose`."""
            res, _ = stereo_residuals(invert_se3(pose), pts, meas3, camera)
            a = np.abs(res)
            inliers = int(np.sum(a.max(axis=1) <= 3 * delta))
            a = np.where(np.isfinite(a), a, 1e6)
            cost = np.sum(np.where(a <= delta, 0.5 * a * a, delta * (a - 0.5 * delta)))
            return float(cost), inliers

        refined = refine_pose(world_from_cam, pts, meas3, camera, iterations=10, huber_delta=delta)
        if not np.isfinite(refined).all():
            return world_from_cam
        (cost_refined, inliers_refined), (cost_guess, inliers_guess) = (
            score(refined),
            score(world_from_cam),
        )
        # A lower cost alone is not enough: from a guess that puts the map behind the camera,
        # the cheapest pose can be one kilometres away that sees every point at the image
        # centre, which fits none of them.
        if cost_refined >= cost_guess or inliers_refined < max(
            cfg.min_pose_observations, inliers_guess
        ):
            return world_from_cam
        return refined

    def _in_window(self, kf_id: int) -> bool:
        if kf_id in self._pending_kfs:
            return True
        return kf_id in self._kf_in_graph and self._in_solver(X(kf_id))

    def _touch_landmark(self, landmark_id: int, kf_id: int) -> None:
        """Book-keeping for a new factor between keyframe `kf_id` and a landmark.

        Fixed-lag mode: the landmark stays in the window as long as this keyframe does.
        Full smoothing: the landmark's earlier observers are covisible with `kf_id`, which
        `_pose_groups` orders last.
        """
        if self.fixed_lag:
            self._landmark_stamp[landmark_id] = self._kf_stamp[kf_id]
            return
        observers = self._lm_observers.setdefault(landmark_id, [])
        self._pending_covisible.update(observers)
        observers.append(kf_id)

    def _add_stereo(
        self,
        kf_id: int,
        cam_from_world: FloatArray,
        ids: NDArray[np.int64],
        meas: FloatArray,
        guesses: dict[int, np.ndarray],
    ) -> int:
        """Gate stereo measurements (vectorised), then stage their factors."""
        cfg = self.config
        stereo = self.stereo
        assert stereo is not None and self._K_stereo is not None
        n = len(ids)
        if n == 0:
            return 0
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        world_from_cam = invert_se3(cam_from_world)
        finite = np.isfinite(meas).all(axis=1)
        safe = np.where(finite[:, None], meas, 0.0)
        disparity = safe[:, 0] - safe[:, 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            depth = stereo.disparity_to_depth(disparity)
            good = finite & (disparity >= cfg.min_disparity) & (depth <= cfg.max_depth)
        _, first = np.unique(ids, return_index=True)
        unique = np.zeros(n, dtype=bool)
        unique[first] = True
        # Current position of every landmark: pending, in the solver, or none (new).
        positions = np.full((n, 3), np.nan)
        existing = np.zeros(n, dtype=bool)
        id_list = ids.tolist()
        for i, lid in enumerate(id_list):
            if not unique[i]:
                continue
            pos = self._landmark_guess(lid)
            if pos is not None:
                positions[i] = pos
                existing[i] = True
            elif lid in self._frozen_landmarks:
                # Marginalised out of the fixed-lag window: start a new variable for it.
                self._lm_generation[lid] = self._lm_generation.get(lid, 0) + 1
                self._frozen_landmarks.pop(lid)
        new = unique & ~existing & good
        if new.any():
            tri = stereo.triangulate(safe[new]) @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
            for j, i in enumerate(np.flatnonzero(new).tolist()):
                guess = guesses.get(id_list[i])
                if guess is None:
                    continue
                # The caller's guess replaces the triangulation only where it fits the
                # measurement: one 1e6 m off would stay there, as its only measurement is kept.
                p = R @ guess + t
                if p[2] > 0.05:
                    err = np.abs(stereo.project(p[None])[0] - safe[i]).max()
                    if err <= cfg.max_init_reprojection:
                        tri[j] = guess
            positions[new] = tri
        with np.errstate(invalid="ignore"):
            p_cam = positions @ R.T + t
            in_front = p_cam[:, 2] > 0.05
            predicted = stereo.project(np.where(in_front[:, None], p_cam, 1.0))
            err_stereo = np.abs(predicted - safe).max(axis=1)
            err_mono = np.linalg.norm(predicted[:, [0, 2]] - safe[:, [0, 2]], axis=1)
        ok_new = new & in_front
        ok_stereo = unique & existing & finite & in_front & good
        ok_stereo &= err_stereo <= cfg.max_init_reprojection
        ok_mono = unique & existing & finite & in_front & ~good & cfg.far_as_mono
        ok_mono &= err_mono <= cfg.max_init_reprojection
        x_key = X(kf_id)
        for i in np.flatnonzero(ok_new).tolist():
            lid = id_list[i]
            self._pending_values.insert(self._lkey(lid), gtsam.Point3(*positions[i]))
            self._pending_landmarks[lid] = positions[i]
        for i in np.flatnonzero(ok_new | ok_stereo).tolist():
            lid = id_list[i]
            self._lm_stereo_count[lid] = self._lm_stereo_count.get(lid, 0) + 1
            self._pending_graph.add(
                gtsam.GenericStereoFactor3D(
                    gtsam.StereoPoint2(*meas[i]),
                    self._stereo_noise,
                    x_key,
                    self._lkey(lid),
                    self._K_stereo,
                )
            )
            self._touch_landmark(lid, kf_id)
        for i in np.flatnonzero(ok_mono).tolist():
            lid = id_list[i]
            self._lm_mono_count[lid] = self._lm_mono_count.get(lid, 0) + 1
            self._pending_graph.add(
                gtsam.GenericProjectionFactorCal3_S2(
                    meas[i, [0, 2]].copy(), self._mono_noise, x_key, self._lkey(lid), self._K_mono
                )
            )
            self._touch_landmark(lid, kf_id)
        accepted = int(ok_new.sum() + ok_stereo.sum() + ok_mono.sum())
        self._constraining += int(ok_stereo.sum() + ok_mono.sum())
        self._pending_gated += n - accepted
        return accepted

    def _add_mono(
        self,
        kf_id: int,
        cam_from_world: FloatArray,
        ids: NDArray[np.int64],
        uv: FloatArray,
        guesses: dict[int, np.ndarray],
    ) -> int:
        cfg = self.config
        finite = np.isfinite(uv).all(axis=1)
        accepted = 0
        for i, lid in enumerate(ids.tolist()):
            if not finite[i]:
                self._pending_gated += 1
                continue
            existing = self._landmark_guess(lid)
            if existing is not None:
                p_cam = cam_from_world[:3, :3] @ existing + cam_from_world[:3, 3]
                if p_cam[2] <= 0.05:
                    self._pending_gated += 1
                    continue
                pred = self.pinhole.project(p_cam)[0]
                if np.linalg.norm(pred - uv[i]) > cfg.max_init_reprojection:
                    self._pending_gated += 1
                    continue
                self._pending_graph.add(
                    gtsam.GenericProjectionFactorCal3_S2(
                        uv[i].copy(), self._mono_noise, X(kf_id), self._lkey(lid), self._K_mono
                    )
                )
                self._touch_landmark(lid, kf_id)
                self._lm_mono_count[lid] = self._lm_mono_count.get(lid, 0) + 1
                accepted += 1
                self._constraining += 1
                continue
            if cfg.mode == "stereo":
                # A monocular sighting of a landmark unknown to the graph cannot place it.
                self._pending_gated += 1
                continue
            track = self._mono_tracks.setdefault(lid, _MonoTrack())
            track.views.append((kf_id, uv[i].copy()))
            if lid in guesses:
                track.guess = guesses[lid]
            if len(track.views) >= cfg.mono_min_views:
                accepted += self._try_init_mono_landmark(lid, track, kf_id)
        return accepted

    def _try_init_mono_landmark(self, lid: int, track: _MonoTrack, kf_id: int) -> int:
        cfg = self.config
        views = [(k, uv) for k, uv in track.views if self._in_window(k)]
        if len(views) < cfg.mono_min_views:
            return 0
        cached = [self._cached_pose(k) for k, _ in views]
        if any(c is None for c in cached):
            return 0
        world_from = np.stack([c[0] for c in cached])  # (V, 4, 4)
        cam_from = np.stack([c[1] for c in cached])
        uvs = np.stack([uv for _, uv in views])  # (V, 2)
        rays = np.einsum("vij,vj->vi", world_from[:, :3, :3], self.pinhole.unproject(uvs))
        if _spread_deg(rays) < cfg.mono_min_parallax_deg:
            return 0
        # The caller's guess may be at another scale or pose than the map (a front end's own
        # state); triangulating from the current pose estimates is consistent with the map.
        # Keep whichever reprojects better into the views.
        best, best_err = None, None
        for point in (track.guess, self._triangulate_dlt(cam_from, uvs)):
            if point is None or not np.isfinite(point).all():
                continue
            err = self._view_errors(point, world_from, cam_from, uvs)
            if err is not None and (best_err is None or np.sum(err**2) < np.sum(best_err**2)):
                best, best_err = point, err
        if best is None or best_err is None or best_err.max() > cfg.max_init_reprojection:
            return 0
        # GTSAM linearises the new factors at the poses' linearisation point, which may lag the
        # estimate by up to the relinearisation threshold: a near point in front of the
        # estimate can be behind that pose, where the factor gives no information.
        point3 = gtsam.Point3(*best)
        for _, _, theta_pose in cached:
            if theta_pose is not None and theta_pose.transformTo(point3)[2] <= 0.05:
                return 0
        self._pending_values.insert(self._lkey(lid), point3)
        self._pending_landmarks[lid] = best
        for k, uv in views:
            self._pending_graph.add(
                gtsam.GenericProjectionFactorCal3_S2(
                    uv.copy(), self._mono_noise, X(k), self._lkey(lid), self._K_mono
                )
            )
        for k, _ in views:
            self._touch_landmark(lid, k)
        self._lm_mono_count[lid] = len(views)
        del self._mono_tracks[lid]
        return 1

    def _cached_pose(self, kf_id: int) -> tuple[FloatArray, FloatArray, gtsam.Pose3 | None] | None:
        """(world_from_cam, cam_from_world, pose at iSAM2's linearisation point or None) of a
        keyframe, cached until the next update (the estimate does not change in between)."""
        if kf_id not in self._pose_cache:
            pose = self._pose_guess(kf_id)
            if pose is None:
                return None
            key = X(kf_id)
            theta = self._isam2().getLinearizationPoint() if self._in_solver(key) else None
            at_theta = theta.atPose3(key) if theta is not None and theta.exists(key) else None
            self._pose_cache[kf_id] = (pose, invert_se3(pose), at_theta)
        return self._pose_cache[kf_id]

    def _view_errors(
        self, point: FloatArray, world_from: FloatArray, cam_from: FloatArray, uvs: FloatArray
    ) -> FloatArray | None:
        """(V,) reprojection errors (px) of `point` (3,) into the views, or None if it is behind
        one of them, or so far that its rays from the cameras meet at less than the minimum
        parallax (its depth would be undetermined)."""
        p_cam = np.einsum("vij,j->vi", cam_from[:, :3, :3], point) + cam_from[:, :3, 3]
        if (p_cam[:, 2] <= 0.05).any():
            return None
        if _spread_deg(point - world_from[:, :3, 3]) < self.config.mono_min_parallax_deg:
            return None
        return np.linalg.norm(self.pinhole.project(p_cam) - uvs, axis=1)

    def _triangulate_dlt(self, cam_from: FloatArray, uvs: FloatArray) -> FloatArray | None:
        """DLT triangulation (3,) world frame from (V, 4, 4) cam_from_world and (V, 2) pixels."""
        P = np.einsum("ij,vjk->vik", self.pinhole.K, cam_from[:, :3, :])  # (V, 3, 4)
        rows = np.concatenate(
            [uvs[:, :1] * P[:, 2] - P[:, 0], uvs[:, 1:] * P[:, 2] - P[:, 1]], axis=0
        )
        _, _, Vt = np.linalg.svd(rows)
        h = Vt[-1]
        if abs(h[3]) < 1e-12:
            return None
        return h[:3] / h[3]

    # ----------------------------------------------------------------- solving
    def update(self) -> UpdateReport:
        """Add everything staged since the last update to iSAM2 and solve incrementally."""
        t0 = time.perf_counter()
        self._pose_cache.clear()
        graph, values = self._pending_graph, self._pending_values
        kfs = tuple(self._pending_kfs)
        new_landmarks = dict(self._pending_landmarks)
        gated = self._pending_gated
        covisible = self._pending_covisible
        self._pending_covisible = set()
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_kfs = []
        self._pending_landmarks = {}
        self._pending_gated = 0
        recovered = False
        marginalized = 0
        if self.fixed_lag:
            marginalized = self._freeze_leaving_window(kfs)
        try:
            result = self._solve(graph, values, kfs, covisible)
            for _ in range(self.config.extra_iterations):
                result = self._solve(gtsam.NonlinearFactorGraph(), gtsam.Values(), (), set())
            if self._pending_ties.size():
                # Keyframes the outlier test cut loose are free until their ties go in: apply
                # the ties and those removals now (rare), not at the next update.
                self._solve(gtsam.NonlinearFactorGraph(), gtsam.Values(), (), set())
        except (RuntimeError, IndexError, ValueError) as exc:
            result = self._recover(graph, values, kfs, new_landmarks, exc)
            recovered = True
        self._kf_in_graph.update(kfs)
        self._lm_in_graph.update(k for k in new_landmarks if self._in_solver(self._lkey(k)))
        self._since_far_sweep += 1
        if recovered or self._since_far_sweep * _FAR_SWEEP_LANDMARKS >= len(self._lm_in_graph):
            recovered |= self._remove_far_landmarks(new_landmarks)
        err_before = err_after = None
        if self.config.evaluate_error and result is not None:
            try:
                err_before = float(result.getErrorBefore())
                err_after = float(result.getErrorAfter())
            except (RuntimeError, TypeError):
                pass
        report = UpdateReport(
            keyframe_ids=kfs,
            new_factors=graph.size(),
            new_landmarks=len(new_landmarks),
            gated=gated,
            variables_reeliminated=result.getVariablesReeliminated() if result else 0,
            variables_relinearized=result.getVariablesRelinearized() if result else 0,
            cliques=result.getCliques() if result else 0,
            error_before=err_before,
            error_after=err_after,
            marginalized=marginalized,
            recovered=recovered,
            duration_ms=(time.perf_counter() - t0) * 1e3,
        )
        self.reports.append(report)
        self._pose_cache.clear()
        return report

    def _solve(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        kfs: tuple[int, ...],
        covisible: set[int],
        force_relinearize: bool = False,
    ) -> gtsam.ISAM2Result | None:
        removals, self._pending_removals = sorted(set(self._pending_removals)), []
        if self._pending_ties.size():
            # The odometry ties that keep keyframes on the map go in with the removals that
            # would cut them loose, whichever update (or optimize_more) applies those.
            combined = gtsam.NonlinearFactorGraph()
            combined.push_back(graph)
            combined.push_back(self._pending_ties)
            graph, self._pending_ties = combined, gtsam.NonlinearFactorGraph()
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
            result = self._isam.update(
                graph,
                values,
                removals,
                self._pose_groups(kfs, covisible),
                no_relin,
                None,
                force_relinearize,
            )
        else:
            stamps: dict[int, float] = {X(k): self._kf_stamp[k] for k in kfs}
            for lid, stamp in self._landmark_stamp.items():
                stamps[self._lkey(lid)] = stamp
            self._landmark_stamp.clear()
            self._isam.update(graph, values, stamps, removals)
            result = self._isam.getISAM2Result()
        if self.uses_qr:
            self._check_qr_solution()
        self._solves += 1
        fresh = self._queue_for_outlier_test(graph, result) if graph.size() else []
        self._schedule_outlier_removal(fresh, covisible.union(kfs))
        return result

    def _remove_far_landmarks(self, new_landmarks: dict[int, FloatArray]) -> bool:
        """Test the measurements of landmarks that drifted beyond `max_depth` and apply the
        removals at once (up to `_FAR_RETEST_ROUNDS` solves), so that the estimate the caller
        gets does not hold them. Returns whether a solve needed the recovery.

        The sweep looks at every landmark, so update() runs it every update only while the map
        has at most `_FAR_SWEEP_LANDMARKS` of them, and proportionally less often beyond (every
        6th update on KITTI 00's open path at 3,000 landmarks, 2.7 % of iSAM2's time there;
        every 47th on the real KITTI 00 BA's 23,000), as well as after every recovery.
        """
        self._since_far_sweep = 0
        recovered = False
        for _ in range(_FAR_RETEST_ROUNDS):
            whole, partial = self._far_landmarks()
            if not whole and not partial:
                break
            pending = len(self._pending_removals)
            self._schedule_outlier_removal([], extra=partial, drop=whole)
            if len(self._pending_removals) == pending:
                break  # every such landmark keeps measurements that fit it
            empty, no_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            try:
                self._solve(empty, no_values, (), set())
            except (RuntimeError, IndexError, ValueError) as exc:
                self._recover(empty, no_values, (), new_landmarks, exc)
                recovered = True
        return recovered

    def _check_qr_solution(self) -> None:
        """Back-substitute now, and refuse a step no real correction makes.

        QR does not check pivots while eliminating; back-substitution (run lazily when an
        estimate is asked for) is where a rank-deficient system throws, so it runs here and the
        caller of update() gets the recovery, not the caller of pose(). A direction that the
        factors leave free but not exactly so (a group of keyframes cut loose from the map)
        does not throw at all: QR solves it, with steps of 1e11 m and more. A step beyond
        `_QR_MAX_STEP` (m or rad) is treated as the indeterminate system it is.
        """
        delta = self._isam2().getDelta()
        step = np.abs(delta.vector())
        if step.size and not step.max() < _QR_MAX_STEP:
            # Name the variable that moved most, as GTSAM names an indeterminate one, so that the
            # recovery can act on it.
            worst, largest = None, -1.0
            for key in self._isam2().getLinearizationPoint().keys():
                if delta.exists(key):
                    m = float(np.nan_to_num(np.abs(delta.at(key)), nan=np.inf).max())
                    if m > largest:
                        worst, largest = key, m
            name = gtsam.DefaultKeyFormatter(worst) if worst is not None else "?"
            raise RuntimeError(
                f"QR solution has a step of {step.max():.3g} (m or rad), largest at Symbol: "
                f"{name}: the system has a free direction"
            )

    def _queue_for_outlier_test(
        self, graph: gtsam.NonlinearFactorGraph, result: gtsam.ISAM2Result
    ) -> list[_Queued]:
        """Queue the just-added measurements for their chi-square test; returns them."""
        indices = list(result.getNewFactorsIndices())
        if len(indices) != graph.size():
            return []
        fresh = []
        for slot, i in zip(indices, range(graph.size()), strict=True):
            factor = graph.at(i)
            if isinstance(factor, _MEASUREMENT_FACTORS):
                entry = (self._solves, int(slot), factor)
                fresh.append(entry)
                self._cull_queues[isinstance(factor, gtsam.GenericProjectionFactorCal3_S2)].append(
                    entry
                )
        return fresh

    def _moved_keyframe_measurements(self, candidates: set[int]) -> list[_Queued]:
        """The measurements of keyframes among `candidates` that moved more than
        `_RETEST_MOVE_M` / `_RETEST_MOVE_RAD` since their measurements were last tested.

        A test only holds at the estimate of its moment. A keyframe that arrived with a bad
        guess and was corrected later (50 m in the fuzz tests) leaves measurements that fitted
        the wrong pose, among them the only ones of its own landmarks, which then drift in the
        robust kernel's tail (one to 29 km)."""
        out: list[_Queued] = []
        for k in candidates:
            if not self._in_solver(X(k)):
                continue
            now = self._isam.calculateEstimatePose3(X(k))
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
            out.extend(self._measurements_on(X(k)))
        return out

    def _measurements_on(self, key: int) -> list[_Queued]:
        """The solver's measurement factors on variable `key`, queued as of this solve."""
        graph = self._isam2().getFactorsUnsafe()
        return [
            (self._solves, int(slot), graph.at(slot))
            for slot in self._isam2().getVariableIndex().at(key)
            if graph.exists(slot) and isinstance(graph.at(slot), _MEASUREMENT_FACTORS)
        ]

    def _fits(self, factor: gtsam.NonlinearFactor, values: gtsam.Values) -> bool:
        """Whether a measurement passes its chi-square test at `values` (always, when its
        test is off)."""
        cfg = self.config
        stereo = isinstance(factor, gtsam.GenericStereoFactor3D)
        limit = cfg.outlier_chi2_stereo if stereo else cfg.outlier_chi2_mono
        residual = factor.unwhitenedError(values)
        return limit is None or float(residual @ residual) * (1.0 / cfg.pixel_sigma**2) <= limit

    def _far_landmarks(self) -> tuple[list[int], list[_Queued]]:
        """Landmarks estimated farther than `max_depth` from every keyframe in the solver.

        The depth gate keeps such points out when they are triangulated, so one found there has
        drifted: a measurement that passed its test at the estimate of that moment (a keyframe
        placed 50 m off, a landmark guess 1e6 m off) no longer holds it, and it sits in the
        robust kernel's tail, kilometres away. Its measurements are tested at the current
        estimate: returns the ids of those landmarks none of whose measurements fits (they go
        whole), and the measurements of the others (tested again one by one by
        `_schedule_outlier_removal`). A monocular map is in the units of its pose guesses.
        """
        cfg = self.config
        if not self._lm_in_graph or (
            cfg.outlier_chi2_stereo is None and cfg.outlier_chi2_mono is None
        ):
            return [], []
        est = self._isam.calculateEstimate()
        keys = np.asarray(est.keys(), dtype=np.uint64)
        point_keys = keys[(keys >> np.uint64(56)) == ord("l")]
        points = gtsam.utilities.extractPoint3(est).reshape(-1, 3)
        # The solver's keyframes only (the window, in fixed-lag mode), so the cost does not grow
        # with the trajectory; being far from them only gets a landmark's measurements tested.
        centres = gtsam.utilities.extractPose3(est).reshape(-1, 12)[:, 9:]
        if not len(points) or not len(centres) or len(points) != len(point_keys):
            return [], []
        distance, _ = cKDTree(centres).query(points)
        far = point_keys[~(distance <= cfg.max_depth)]
        self.far_tested += int(far.size)
        whole: list[int] = []
        partial: list[_Queued] = []
        for key in far.tolist():
            lid = self._landmark_id(key)
            if lid is None:
                continue
            queued = self._measurements_on(key)
            if queued and not any(self._fits(factor, est) for _, _, factor in queued):
                whole.append(lid)
            else:
                partial.extend(queued)
        return whole, partial

    def _schedule_outlier_removal(
        self,
        fresh: list[_Queued],
        active: set[int] = frozenset(),
        extra: list[_Queued] | tuple[()] = (),
        drop: list[int] | tuple[()] = (),
    ) -> None:
        """Mark measurements for removal at the next update.

        - `fresh` (just added): those whose landmark the solve put behind the camera. GTSAM's
          factor gives such a point no information, so once relinearised there it would make
          the system indeterminate.
        - Queued ones `outlier_check_delay_stereo` / `_mono` solves old: those whose residual
          fails the chi-square test at the estimate of that moment (ORB-SLAM-style culling
          after a robust solve).

        - Stereo measurements that passed as their landmark's only one, `_LONE_RECHECK_SOLVES`
          solves later: at the first test a new landmark fits by construction (it was just
          triangulated from it), and only a settled keyframe shows whether it does.
        - The measurements of keyframes in `active` that moved since their test, and `extra`
          ones (landmarks that drifted beyond `max_depth`): tested again at the estimate.
        - Every measurement of the landmarks in `drop` (drifted, and none of them fits).

        A measurement goes only if its landmark keeps a stereo measurement (stereo) or two views
        (mono); a landmark that cannot spare it is dropped whole.
        """
        cfg = self.config
        due = []
        delays = (cfg.outlier_check_delay_stereo, cfg.outlier_check_delay_mono)
        for queue, delay in zip(self._cull_queues, delays, strict=True):
            while queue and self._solves - queue[0][0] >= delay:
                due.append(queue.popleft())
        rechecks = []
        while self._recheck and self._solves - self._recheck[0][0] >= _LONE_RECHECK_SOLVES:
            rechecks.append(self._recheck.popleft())
        if active and not self.fixed_lag:
            rechecks.extend(self._moved_keyframe_measurements(active))
        rechecks.extend(extra)
        if cfg.outlier_chi2_stereo is None and cfg.outlier_chi2_mono is None:
            due = rechecks = []
        if not due and not fresh and not rechecks and not drop:
            return
        solver_graph = self._isam2().getFactorsUnsafe()
        estimates = gtsam.Values()

        def in_slot(slot: int, factor: gtsam.NonlinearFactor) -> bool:
            return bool(solver_graph.exists(slot) and solver_graph.at(slot).equals(factor, 1e-12))

        start = len(self._pending_removals)
        dropped = sum(self._drop_landmark(lid, self._lkey(lid)) for lid in drop)
        for chi2_test, recheck, entries in (
            (False, False, fresh),
            (True, False, due),
            (True, True, rechecks),
        ):
            for _, slot, factor in entries:
                stereo = isinstance(factor, gtsam.GenericStereoFactor3D)
                limit = cfg.outlier_chi2_stereo if stereo else cfg.outlier_chi2_mono
                if chi2_test and limit is None:
                    continue
                pose_key, point_key = factor.keys()
                lid = self._landmark_id(point_key)
                if lid is None or not (self._in_solver(pose_key) and self._in_solver(point_key)):
                    continue  # marginalised or dropped meanwhile
                if chi2_test and not in_slot(slot, factor):
                    continue  # no longer in that slot
                for key in (pose_key, point_key):
                    if not estimates.exists(key):
                        if key == pose_key:
                            estimates.insert(key, self._isam.calculateEstimatePose3(key))
                        else:
                            estimates.insert(key, self._isam.calculateEstimatePoint3(key))
                if chi2_test:
                    if self._fits(factor, estimates):
                        if stereo and not recheck and self._lm_stereo_count.get(lid, 0) <= 1:
                            # A landmark's only measurement fits it as triangulated; test it
                            # again once its keyframe has settled.
                            self._recheck.append((self._solves, slot, factor))
                        continue
                else:
                    pose = estimates.atPose3(pose_key)
                    if pose.transformTo(estimates.atPoint3(point_key))[2] > 0.05:
                        continue
                n_stereo = self._lm_stereo_count.get(lid, 0)
                n_mono = self._lm_mono_count.get(lid, 0)
                if not stereo and n_stereo == 0 and (not chi2_test or n_mono < 3):
                    # A monocular point behind a camera has diverged, and one with a single
                    # view left would have a free depth: either way the landmark would make the
                    # system indeterminate, so it goes whole (a later sighting starts anew).
                    dropped += self._drop_landmark(lid, point_key)
                    continue
                if stereo and n_stereo < 2 and n_mono == 0 and chi2_test:
                    # A landmark whose one measurement does not fit it: its robust weight is
                    # next to nothing, so nothing holds it (one drifted to 3.4 km). It goes.
                    dropped += self._drop_landmark(lid, point_key)
                    continue
                if not chi2_test and not in_slot(slot, factor):
                    continue  # (fixed lag) marginalised in the solve that added it
                if stereo and n_stereo >= 2:
                    self._lm_stereo_count[lid] = n_stereo - 1
                elif not stereo:
                    self._lm_mono_count[lid] = n_mono - 1
                else:
                    continue
                self._pending_removals.append(slot)
        if dropped:
            log.debug("outlier test: dropped %d landmarks", dropped)
        new = self._pending_removals[start:]
        if new and self._removals_may_cut_keyframes_loose(solver_graph, new):
            self._tie_loose_keyframes(solver_graph)

    def _removals_may_cut_keyframes_loose(
        self, solver_graph: gtsam.NonlinearFactorGraph, slots: list[int]
    ) -> bool:
        """Whether the removals of `slots` (pending ones not counted before) take a quarter of
        some keyframe's factors, leave it fewer than twice `min_pose_observations`, or bring the
        removals from it to half its links to the map (the cheap test before the connectivity
        check).

        The chi-square test takes about 5 % of a keyframe's measurements when its pose is right
        (the test's false alarms); when most of them fail together the pose is wrong, and its
        links to the map may be what goes. A keyframe that mostly starts landmarks of its own
        has few links, and can lose them all in a small share of its factors."""
        removed: dict[int, int] = {}
        for slot in set(slots):
            if solver_graph.exists(slot):
                for key in solver_graph.at(slot).keys():
                    if gtsam.Symbol(key).chr() == ord("x"):
                        removed[key] = removed.get(key, 0) + 1
        index = self._isam2().getVariableIndex()
        floor = 2 * self.config.min_pose_observations
        loose = False
        for key, n in removed.items():
            kf = int(gtsam.Symbol(key).index())
            self._kf_removed[kf] = self._kf_removed.get(kf, 0) + n
            total = len(index.at(key))
            links = self._kf_links.get(kf, total)
            if 4 * n >= total or total - n < floor or 0 < links <= 2 * self._kf_removed[kf]:
                loose = True
        return loose

    def _tie_loose_keyframes(self, solver_graph: gtsam.NonlinearFactorGraph) -> None:
        """Tie keyframes that the pending removals would cut off from the gauge to the map.

        The outlier test removes measurements one by one; when a keyframe's pose is wrong (a
        bad guess), most of its measurements of the map fail together, and what is left can be
        a keyframe, or a group of keyframes sharing only their own landmarks, that nothing ties
        to the first pose: a free rigid motion, which Cholesky refuses and QR turns into a map
        thousands of kilometres wide. Each such group is tied to the keyframe before it by an
        odometry factor at the current relative estimate (as a keyframe that arrives with too
        few known landmarks is), applied with the removals.
        """
        removed = set(self._pending_removals)
        factors = [
            solver_graph.at(slot)
            for slot in range(solver_graph.size())
            if slot not in removed and solver_graph.exists(slot)
        ]
        # Ties already pending (an earlier test of the same update) hold their keyframes.
        factors += [self._pending_ties.at(i) for i in range(self._pending_ties.size())]
        # This update's keyframes are in the solver but not yet in _kf_in_graph.
        in_solver = [k for k in self._kf_order if self._in_solver(X(k))]
        for k, prev in _loose_keyframes(factors, in_solver, self.config.min_pose_observations):
            rel = self._isam.calculateEstimatePose3(X(prev)).between(
                self._isam.calculateEstimatePose3(X(k))
            )
            self._pending_ties.add(
                gtsam.BetweenFactorPose3(X(prev), X(k), rel, self._odometry_noise())
            )
            log.warning(
                "keyframe %d lost its link to the map in the outlier test; tied to keyframe %d "
                "by an odometry factor",
                k,
                prev,
            )

    def _odometry_noise(self, scale: float = 1.0) -> gtsam.noiseModel.Base:
        cfg = self.config
        sigmas = np.array([cfg.odometry_rot_sigma] * 3 + [cfg.odometry_trans_sigma] * 3)
        return gtsam.noiseModel.Diagonal.Sigmas(scale * sigmas)

    def _drop_landmark(self, lid: int, key: int) -> bool:
        """Remove every factor on landmark `lid` (variable `key`) at the next update; GTSAM then
        removes the variable. A later observation of `lid` creates a new variable.

        Returns False, and drops nothing, when a fixed-lag marginal holds the landmark: removing
        that factor would take the prior of every variable it holds with it (once 110 landmarks).
        """
        graph = self._isam2().getFactorsUnsafe()
        slots = [int(i) for i in self._isam2().getVariableIndex().at(key)]
        if not all(isinstance(graph.at(i), _MEASUREMENT_FACTORS) for i in slots if graph.exists(i)):
            return False
        self._pending_removals.extend(slots)
        self._lm_in_graph.discard(lid)
        self._lm_generation[lid] = self._lm_generation.get(lid, 0) + 1
        self._lm_mono_count.pop(lid, None)
        self._lm_stereo_count.pop(lid, None)
        self._lm_observers.pop(lid, None)
        self._landmark_stamp.pop(lid, None)
        self.dropped_landmarks += 1
        return True

    def _pose_groups(
        self, kfs: tuple[int, ...], covisible: set[int], present: set[int] | None = None
    ) -> gtsam.KeyGroupMap:
        """Order the active poses last in iSAM2's elimination: the new keyframes and the
        keyframes covisible with them (they share a landmark).

        iSAM2's default ordering puts every key touched by the new factors last; with a thousand
        landmarks observed per keyframe that makes one dense root clique of all of them and each
        update costs seconds. Constraining the active poses after everything else (group 1) is
        the Schur-complement order bundle adjustment wants: the landmarks they observe are
        eliminated first, and the poses sit at the root of the Bayes tree, where the next
        keyframe's factors land. Older poses stay in group 0 with the landmarks, where COLAMD
        orders them by degree. Putting every pose in group 1 instead measured 20 % slower on the
        200-keyframe circle, same error. Only groups 0 and 1 are used: CCOLAMD needs every
        group number below the number of variables it orders, and an update can involve just two.

        Args:
            kfs: keyframes added in this update.
            covisible: keyframes sharing a landmark with them.
            present: if given, only keys in this set are constrained (a rebuilt graph).
        """
        groups = gtsam.KeyGroupMap()
        for k in covisible.union(kfs):
            key = X(k)
            if (k in self._kf_in_graph or k in kfs) and (present is None or key in present):
                groups.insert2(key, 1)
        return groups

    def _freeze_leaving_window(self, kfs: tuple[int, ...]) -> int:
        """Record the estimates of variables the fixed-lag smoother is about to marginalise."""
        if not kfs:
            return 0
        newest = max(self._kf_stamp[k] for k in kfs)
        cutoff = newest - float(self.config.fixed_lag or 0)
        timestamps = self._isam.timestamps()
        leaving = [int(k) for k, stamp in timestamps.items() if stamp < cutoff]
        if not leaving:
            return 0
        leaving_set = set(leaving)
        for kf in list(self._kf_in_graph):
            if X(kf) in leaving_set:
                self._frozen_poses[kf] = matrix_from_pose3(self._isam.calculateEstimatePose3(X(kf)))
                self._kf_in_graph.discard(kf)
        for lid in list(self._lm_in_graph):
            key = self._lkey(lid)
            if key in leaving_set and lid not in self._landmark_stamp:
                self._frozen_landmarks[lid] = np.asarray(self._isam.calculateEstimatePoint3(key))
                self._lm_in_graph.discard(lid)
                # A later sighting starts a new variable: its counts start from zero (a stale
                # count let the outlier test remove the new variable's only measurement).
                self._lm_stereo_count.pop(lid, None)
                self._lm_mono_count.pop(lid, None)
        return len(leaving)

    def _recover(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        kfs: tuple[int, ...],
        new_landmarks: dict[int, FloatArray],
        exc: Exception,
    ) -> gtsam.ISAM2Result | None:
        """Rebuild the solver from its factors, dropping progressively more until it solves.

        Called when an iSAM2 update raised `exc`. A monocular Cholesky solver is rebuilt with QR
        from then on. Level 0 drops the new factors on the variable GTSAM named; level 1 every
        new landmark; from level 2 on, old factors on every landmark GTSAM names go too (that
        landmark is lost, the rest of the map is kept); from level 20 on every new measurement is
        dropped (new keyframes keep an odometry tie).
        """
        self._pending_removals = []
        self._pending_ties = gtsam.NonlinearFactorGraph()
        for queue in self._cull_queues:
            queue.clear()  # slots refer to the solver being replaced
        self._recheck.clear()
        if self.config.mode == "mono" and not self.uses_qr:
            # Cholesky squares the condition number of the weakly determined monocular scale;
            # QR had no recoveries on any variant of the real BA (see BackendConfig).
            self._qr_fallback = True
            log.info("monocular system ill-conditioned for Cholesky: factorising with QR from now")
        match = _INDETERMINATE_RE.search(str(exc))
        log.warning(
            "iSAM2 update failed near %s; rebuilding without the culprit",
            match.group(0) if match else str(exc).strip().splitlines()[0],
        )
        old = self._isam.getFactors() if self.fixed_lag else self._isam.getFactorsUnsafe()
        theta = self._isam2().getLinearizationPoint()
        culprits: set[int] = set()
        if match:
            culprits.add(gtsam.symbol(match.group(1), int(match.group(2))))
        # A later solve of the same update (ties, extra iterations) may have removed variables
        # that this update's factors name: those factors cannot be kept.
        named = [graph.at(i) for i in range(graph.size())]
        available = [f for f in named if all(theta.exists(k) or values.exists(k) for k in f.keys())]
        if len(available) < len(named):
            graph = gtsam.NonlinearFactorGraph()
            for f in available:
                graph.push_back(f)
        old_factors = self._old_factors(old, graph)
        new_lm_keys = {self._lkey(lid) for lid in new_landmarks}
        new_pose_keys = {X(k) for k in kfs}
        last_exc: Exception = exc
        anchor_all = False
        # Ten times the odometry sigmas: enough to make every pose determined, too weak to move
        # one that its measurements fix (their information is thousands of times larger).
        weak = self._odometry_noise(10.0)
        weak_point = gtsam.noiseModel.Isotropic.Sigma(3, 10.0 * self.config.odometry_trans_sigma)
        for level in range(40):
            if level == 2:
                # Many marginal landmarks at once: find them all rather than one per rebuild.
                culprits |= self._degenerate_landmarks(old_factors, graph, theta, values)
                everything = list(old_factors) + [graph.at(i) for i in range(graph.size())]
                keys = set(theta.keys()) | set(values.keys())
                culprits |= self._uninformed_landmarks(everything, _values_of(keys, theta, values))
            culprit_landmarks = {c for c in culprits if gtsam.Symbol(c).chr() == ord("l")}
            keep = gtsam.NonlinearFactorGraph()
            orphaned: set[int] = set()  # poses that lose factors with the dropped landmarks
            for f in old_factors:
                if level >= 2 and culprit_landmarks.intersection(f.keys()):
                    orphaned.update(k for k in f.keys() if gtsam.Symbol(k).chr() == ord("x"))
                    continue
                keep.push_back(f)
            dropped = 0
            for i in range(graph.size()):
                f = graph.at(i)
                keys = set(f.keys())
                drop = (
                    bool(culprits & keys)
                    or (level >= 1 and bool(new_lm_keys & keys))
                    or (level >= 20 and len(keys) > 1 and not keys <= new_pose_keys)
                )
                if drop:
                    dropped += 1
                else:
                    keep.push_back(f)
            used = set(keep.keyVector())
            init = _values_of(used, theta, values)
            sig = self._odometry_noise()
            # Dropping landmarks can cut poses loose from the map (monocular: only their scale,
            # or all of a few keyframes after a turn): tie each such pose to the keyframe before
            # it at the current relative estimate, which holds what the landmarks no longer do
            # without pulling the map.
            for key in sorted(orphaned - new_pose_keys, key=lambda k: gtsam.Symbol(k).index()):
                prev = self._previous_in_graph(int(gtsam.Symbol(key).index()), used)
                if prev is None or not theta.exists(key):
                    continue
                if not init.exists(key):
                    init.insert(key, theta.atPose3(key))
                    used.add(key)
                rel = init.atPose3(X(prev)).between(init.atPose3(key))
                keep.add(gtsam.BetweenFactorPose3(X(prev), key, rel, sig))
            for k in kfs:
                pose = values.atPose3(X(k))
                prev = self._previous_in_graph(k, used)
                if prev is not None:
                    rel = init.atPose3(X(prev)).between(pose)
                    keep.add(gtsam.BetweenFactorPose3(X(prev), X(k), rel, sig))
                else:
                    keep.add(gtsam.PriorFactorPose3(X(k), pose, sig))
                if not init.exists(X(k)):
                    init.insert(X(k), pose)
                used.add(X(k))
            for c in culprits - culprit_landmarks:
                if init.exists(c):
                    keep.add(gtsam.PriorFactorPose3(c, init.atPose3(c), sig))
            if anchor_all:
                for key in used:
                    if gtsam.Symbol(key).chr() == ord("x"):
                        keep.add(gtsam.PriorFactorPose3(key, init.atPose3(key), weak))
            if level >= _LAST_RESORT_LEVEL:
                # Still failing: a weak prior on every landmark as well, so that no variable can
                # be free. It keeps the map, at a bias far below the measurements' information.
                # And QR: a pose 170 m off in a 20 m scene left a system whose eigenvalues span
                # 0.04 to 1e12, positive definite, yet refused by Cholesky at every level.
                if not self.uses_qr:
                    self._qr_fallback = True
                    log.warning("recovery: factorising with QR from now")
                for key in used:
                    if gtsam.Symbol(key).chr() != ord("x"):
                        keep.add(gtsam.PriorFactorPoint3(key, init.atPoint3(key), weak_point))
            # What was dropped (and what the outlier test removed before) can leave groups of
            # keyframes that nothing ties to the gauge: tie them as the outlier test does.
            present = [k for k in self._kf_order if X(k) in used]
            factors = [keep.at(i) for i in range(keep.size())]
            for k, prev in _loose_keyframes(factors, present, self.config.min_pose_observations):
                rel = init.atPose3(X(prev)).between(init.atPose3(X(k)))
                keep.add(gtsam.BetweenFactorPose3(X(prev), X(k), rel, sig))
            self._isam = self._make_solver()
            self._isam_updates = 1  # the rebuild below
            self._pending_removals = []
            try:
                if self.fixed_lag:
                    stamps = {key: self._stamp_of_key(key) for key in init.keys()}
                    self._isam.update(keep, init, stamps)
                    result = self._isam.getISAM2Result()
                else:
                    groups = self._pose_groups(kfs, set(), present=used)
                    result = self._isam.update(keep, init, [], groups)
                if self.uses_qr:
                    self._check_qr_solution()
            except (RuntimeError, IndexError, ValueError) as again:
                last_exc = again
                match = _INDETERMINATE_RE.search(str(again))
                log.debug("recovery level %d failed near %s", level, match[0] if match else again)
                if match:
                    named = gtsam.symbol(match.group(1), int(match.group(2)))
                    if named in culprits and match.group(1) == "x" and not anchor_all:
                        # A pose named again although its prior held it: the indeterminate
                        # part is elsewhere in its clique. With a redescending kernel such as
                        # Tukey, measurements whose residuals all exceed it weigh nothing, which
                        # leaves keyframes and landmarks without information.
                        anchor_all = True
                        uninformed = self._uninformed_landmarks(
                            [keep.at(i) for i in range(keep.size())], init
                        )
                        culprits |= uninformed
                        log.warning(
                            "recovery: %s stays indeterminate; adding a weak prior on every pose "
                            "and dropping %d landmarks that their measurements do not determine",
                            match.group(0),
                            len(uninformed),
                        )
                    culprits.add(named)
                continue
            for lid in list(new_landmarks):
                if self._lkey(lid) not in used:
                    new_landmarks.pop(lid)
            for lid in list(self._lm_in_graph):
                if self._lkey(lid) not in used:
                    self._lm_in_graph.discard(lid)
            self._recount_measurements(keep)
            log.info(
                "recovered at level %d after dropping %d new factors (culprits %s)",
                level,
                dropped,
                [gtsam.DefaultKeyFormatter(c) for c in culprits],
            )
            return result
        raise RuntimeError(
            "iSAM2 could not be recovered after dropping the new factors"
        ) from last_exc

    @staticmethod
    def _uninformed_landmarks(
        factors: list[gtsam.NonlinearFactor], values: gtsam.Values
    ) -> set[int]:
        """Landmark keys whose measurements among `factors`, linearised (robust weights
        included) at `values`, leave a direction of the point without information."""
        info: dict[int, np.ndarray] = {}
        for f in factors:
            if not isinstance(f, _MEASUREMENT_FACTORS):
                continue
            point_key = f.keys()[1]
            A, _ = f.linearize(values).jacobian()
            J = A[:, 6:9]  # keys are (pose, point): the point's 3 columns follow the pose's 6
            info[point_key] = info.get(point_key, np.zeros((3, 3))) + J.T @ J
        return {key for key, H in info.items() if np.linalg.eigvalsh(H)[0] < 1e-9}

    def _recount_measurements(self, graph: gtsam.NonlinearFactorGraph) -> None:
        """Reset each landmark's measurement counts (and observers) to what `graph`, the rebuilt
        solver's factors, holds.

        A rebuild drops factors, and whole landmarks, behind the counts' back. The outlier test
        relies on them to leave every landmark a measurement; a stale count let it remove a
        re-created landmark's only one, and GTSAM then removed the variable the map still named.
        """
        stereo: dict[int, int] = {}
        mono: dict[int, int] = {}
        observers: dict[int, list[int]] = {}
        for i in range(graph.size()):
            f = graph.at(i)
            if not isinstance(f, _MEASUREMENT_FACTORS):
                continue
            pose_key, point_key = f.keys()
            lid = self._landmark_id(point_key)
            if lid is None:
                continue
            counts = stereo if isinstance(f, gtsam.GenericStereoFactor3D) else mono
            counts[lid] = counts.get(lid, 0) + 1
            kf = int(gtsam.Symbol(pose_key).index())
            seen = observers.setdefault(lid, [])
            if kf not in seen:
                seen.append(kf)
        self._lm_stereo_count = stereo
        self._lm_mono_count = mono
        if not self.fixed_lag:
            self._lm_observers = observers

    @staticmethod
    def _old_factors(
        solver_graph: gtsam.NonlinearFactorGraph, new: gtsam.NonlinearFactorGraph
    ) -> list[gtsam.NonlinearFactor]:
        """The solver's factors minus the ones the failed update added.

        With `findUnusedFactorSlots` new factors may sit in reused slots anywhere, so they are
        recognised by their keys and `equals`, not by position.
        """
        by_keys: dict[tuple[int, ...], list[gtsam.NonlinearFactor]] = {}
        for i in range(new.size()):
            f = new.at(i)
            by_keys.setdefault(tuple(f.keys()), []).append(f)
        out = []
        for i in range(solver_graph.size()):
            if not solver_graph.exists(i):
                continue
            f = solver_graph.at(i)
            candidates = by_keys.get(tuple(f.keys()))
            if candidates:
                match = next((c for c in candidates if f.equals(c, 1e-12)), None)
                if match is not None:
                    candidates.remove(match)
                    continue
            out.append(f)
        return out

    def _degenerate_landmarks(
        self,
        old_factors: list[gtsam.NonlinearFactor],
        new: gtsam.NonlinearFactorGraph,
        theta: gtsam.Values,
        values: gtsam.Values,
    ) -> set[int]:
        """Landmark keys that only monocular factors constrain and that lack parallax or lie
        behind one of their cameras at the current linearisation point."""
        centres: dict[int, list[FloatArray]] = {}
        has_stereo: set[int] = set()
        behind: set[int] = set()
        points: dict[int, FloatArray] = {}
        factors = list(old_factors) + [new.at(i) for i in range(new.size())]
        for f in factors:
            stereo = isinstance(f, gtsam.GenericStereoFactor3D)
            if not stereo and not isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
                continue
            pose_key, point_key = f.keys()
            if stereo:
                has_stereo.add(point_key)
                continue
            src_p = theta if theta.exists(pose_key) else values
            src_l = theta if theta.exists(point_key) else values
            if not (src_p.exists(pose_key) and src_l.exists(point_key)):
                continue
            pose = src_p.atPose3(pose_key)
            if point_key not in points:
                points[point_key] = np.asarray(src_l.atPoint3(point_key))
            if pose.transformTo(points[point_key])[2] <= 0.05:
                behind.add(point_key)
            centres.setdefault(point_key, []).append(np.asarray(pose.translation()))
        limit_deg = self.config.mono_min_parallax_deg / 2
        flagged = set(behind - has_stereo)
        for key, cs in centres.items():
            if key in has_stereo or key in flagged:
                continue
            if _spread_deg(np.asarray(cs) - points[key]) < limit_deg:
                flagged.add(key)
        log.info("recovery: %d degenerate monocular landmarks", len(flagged))
        return flagged

    def _previous_in_graph(self, kf_id: int, used: set[int]) -> int | None:
        earlier = [k for k in self._kf_order if k < kf_id and X(k) in used]
        return earlier[-1] if earlier else None

    def _stamp_of_key(self, key: int) -> float:
        sym = gtsam.Symbol(key)
        if sym.chr() == ord("x"):
            return self._kf_stamp.get(int(sym.index()), 0.0)
        return max(self._kf_stamp.values()) if self._kf_stamp else 0.0

    def optimize_more(self, iterations: int = 3) -> None:
        """Run extra iSAM2 iterations with no new factors, relinearising whatever moved more than
        the threshold regardless of `relinearize_skip` (converges the estimate). An iteration that
        meets an indeterminate system rebuilds the graph as `update()` does."""
        self._pose_cache.clear()
        for _ in range(iterations):
            empty, no_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            try:
                self._solve(empty, no_values, (), set(), force_relinearize=True)
            except (RuntimeError, IndexError, ValueError) as exc:
                self._recover(empty, no_values, (), {}, exc)
        self._remove_far_landmarks({})

    # ----------------------------------------------------------------- results
    @property
    def keyframe_ids(self) -> list[int]:
        """Ids of every keyframe that reached the graph, in order."""
        return [k for k in self._kf_order if k in self._kf_in_graph or k in self._frozen_poses]

    def pose(self, kf_id: int) -> FloatArray:
        """(4, 4) current world_from_cam estimate of a keyframe."""
        if kf_id in self._kf_in_graph and self._in_solver(X(kf_id)):
            return matrix_from_pose3(self._isam.calculateEstimatePose3(X(kf_id)))
        if kf_id in self._frozen_poses:
            return self._frozen_poses[kf_id]
        raise KeyError(f"keyframe {kf_id} is not in the back end")

    def poses(self) -> dict[int, FloatArray]:
        """Every keyframe's world_from_cam (4, 4) estimate (marginalised: last value)."""
        out = dict(self._frozen_poses)
        if self._kf_in_graph:
            est = self._isam.calculateEstimate()
            for k in self._kf_in_graph:
                if est.exists(X(k)):
                    out[k] = matrix_from_pose3(est.atPose3(X(k)))
        return dict(sorted(out.items()))

    def recent_poses(self, count: int) -> dict[int, FloatArray]:
        """world_from_cam of the last `count` keyframes still in the solver."""
        recent = [k for k in self._kf_order if k in self._kf_in_graph][-count:]
        return {k: matrix_from_pose3(self._isam.calculateEstimatePose3(X(k))) for k in recent}

    def landmarks(self) -> tuple[NDArray[np.int64], FloatArray]:
        """(L,) landmark ids and (L, 3) world positions, metres."""
        out = dict(self._frozen_landmarks)
        if self._lm_in_graph:
            est = self._isam.calculateEstimate()
            for lid in self._lm_in_graph:
                key = self._lkey(lid)
                if est.exists(key):
                    out[lid] = np.asarray(est.atPoint3(key))
        ids = np.array(sorted(out), dtype=np.int64)
        pts = np.array([out[i] for i in ids.tolist()], dtype=np.float64).reshape(-1, 3)
        return ids, pts

    def landmark_positions(self, ids: np.ndarray) -> dict[int, FloatArray]:
        """World positions (3,) of the requested landmarks that exist."""
        out: dict[int, FloatArray] = {}
        for lid in np.asarray(ids, dtype=np.int64).tolist():
            if lid in self._lm_in_graph:
                out[lid] = np.asarray(self._isam.calculateEstimatePoint3(self._lkey(lid)))
            elif lid in self._frozen_landmarks:
                out[lid] = self._frozen_landmarks[lid]
        return out

    def marginal_covariance(self, kf_id: int) -> FloatArray:
        """(6, 6) marginal covariance of a keyframe pose in GTSAM's Pose3 tangent space.

        Order (rx, ry, rz, tx, ty, tz): rad and metres, expressed in the camera (body) frame.

        Raises:
            KeyError: the keyframe is not in the solver (never added, or out of the window).
            UndeterminedPoseError: the factors leave the pose free, so no finite covariance.
        """
        if kf_id not in self._kf_in_graph or not self._in_solver(X(kf_id)):
            raise KeyError(f"keyframe {kf_id} is not (or no longer) in the solver")
        cov = np.asarray(self._isam.marginalCovariance(X(kf_id)), dtype=np.float64)
        if not np.isfinite(cov).all():
            # QR does not check pivots: a pose that its factors leave free (under Tukey, every
            # measurement beyond the kernel weighs nothing) gets NaN here rather than an error.
            raise UndeterminedPoseError(
                f"keyframe {kf_id}: the current factors do not determine its pose (its marginal "
                "covariance is not finite); a later update may tie it to the map"
            )
        return cov

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """A copy of the factor graph held by the solver (null slots dropped)."""
        src = self._isam.getFactors() if self.fixed_lag else self._isam.getFactorsUnsafe()
        out = gtsam.NonlinearFactorGraph()
        for i in range(src.size()):
            if src.exists(i):
                out.push_back(src.at(i))
        return out

    def estimate(self) -> gtsam.Values:
        """The full current iSAM2 estimate as gtsam.Values."""
        return self._isam.calculateEstimate()

    def linearization_point(self) -> gtsam.Values:
        return self._isam2().getLinearizationPoint()

    @property
    def num_landmarks(self) -> int:
        return len(self._lm_in_graph) + len(self._frozen_landmarks)

    @property
    def num_keyframes(self) -> int:
        return len(self._kf_in_graph) + len(self._frozen_poses)
