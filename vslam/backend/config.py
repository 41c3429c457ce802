"""Back-end configuration: a frozen dataclass with named presets."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from vslam.config import Config, ConfigError, lookup_preset

RobustKernel = Literal["huber", "cauchy", "tukey", "none"]


@dataclass(frozen=True)
class BackendConfig(Config):
    """Parameters of the iSAM2 bundle-adjustment back end.

    Attributes:
        mode: "stereo" (GenericStereoFactor3D) or "mono" (GenericProjectionFactorCal3_S2).
        pixel_sigma: measurement standard deviation, pixels (each of uL, uR, v or u, v).
        robust: robust kernel applied to every projection factor.
        robust_k: kernel threshold in whitened units (multiples of pixel_sigma).
        relinearize_rotation: iSAM2 relinearises a pose whose rotation delta exceeds this (rad),
        relinearize_translation: or whose translation delta exceeds this (m),
        relinearize_landmark: and a landmark whose delta exceeds this (m). Looser thresholds are
            faster but drift from batch LM on revisits and on monocular BA, and let iSAM2 meet
            indeterminate systems on long runs (README, Benchmarks); hence 0.01 for all.
        relinearize_threshold: if set, one threshold for every variable and dimension instead of
            the three above (e.g. 1e-5 to match batch exactly).
        relinearize_skip: relinearise every this many updates. In monocular mode the variables
            added in the last `relinearize_skip` updates are still relinearised at every update
            (iSAM2's noRelinKeys hold the rest): a new monocular landmark's depth is poorly known
            when it enters, and a stale linearisation of the recent stretch lets its scale drift.
            GTSAM's fixed-lag smoother takes no such keys, so monocular fixed-lag runs relinearise
            every update (with a warning).
        partial_relinearization_check: iSAM2 checks for relinearisation only in the cliques the
            update touched (faster, same error). It skips the subtree under a clique that did not
            move, so a weakly seen landmark can stay about 1e-4 m from the batch optimum; turn it
            off when iSAM2 must match batch exactly.
        factorization: "cholesky" or "qr". On monocular problems the scale of a stretch of
            keyframes is weakly determined; Cholesky squares the condition number and then meets
            numerically indeterminate systems (or goes wrong silently), which QR avoids at a
            higher cost on dense problems. Hence Cholesky by default, and a monocular solver
            switches to QR for the rest of the run after its first rebuild
            (`Isam2Backend.uses_qr`).
        optimizer: "gauss_newton" or "dogleg".
        fixed_lag: number of keyframes kept in a sliding window (None = full smoothing).
        confirm_keyframes: keyframes that must see a stereo landmark before it enters the
            graph. 2: its first sighting waits until a second keyframe sees it (the map's
            first keyframe excepted), and is culled, from the graph and the pipeline's map,
            when none of the next `confirm_window` keyframes does (ORB-SLAM's map-point
            culling): a landmark seen once is a free variable that carries no information on
            any pose, only cost. 1 (default): every sighting enters at once. 2 is not the
            default yet: it cuts the graph's landmarks by about 70 % on KITTI, but the ATE
            came out worse on the real clips (benchmarks/map_quality.py prints both), and 3
            seeds of the hostile-input fuzzers end metres off with it.
        confirm_window: keyframes a first sighting waits for its confirmation before it is
            forgotten.
        min_disparity: stereo observations with a smaller disparity (px) are gated out.
        max_depth: observations triangulating beyond this depth (m) are gated out.
        far_as_mono: stereo observations failing the disparity gate become monocular factors
            when the landmark already exists.
        max_init_reprojection: a new observation of an existing landmark whose reprojection error
            at the current estimate exceeds this (px) is dropped before it reaches the graph.
        mono_min_views: a monocular landmark enters the graph once seen by this many keyframes.
        mono_min_parallax_deg: and its rays span at least this angle.
        prior_rot_sigma, prior_trans_sigma: gauge prior on the first pose (rad, m).
        scale_prior_sigma: monocular scale prior on the first landmark's position (m).
        min_pose_observations: a keyframe with fewer valid observations is tied to the previous
            keyframe by a weak odometry factor so the system stays well determined.
        odometry_rot_sigma, odometry_trans_sigma: sigmas of that factor (rad, m).
        outlier_chi2_stereo, outlier_chi2_mono: a measurement is removed from the graph (at the
            next update) when its squared whitened residual exceeds this, tested the number of
            solves below after it was added (95 % chi-square quantiles for 3 and 2 dof); None
            keeps every measurement. A landmark always keeps enough measurements to stay
            determined; a monocular one that cannot spare the view is dropped whole.
        outlier_check_delay_stereo, outlier_check_delay_mono: solves to wait before that test.
            iSAM2 takes one Gauss-Newton step per update. A stereo landmark is fixed by one view,
            so the first step already places a new keyframe well and it is tested at once. A
            monocular keyframe's residuals right after its first update still show its initial
            guess, so testing it at once would remove measurements that fit at the final
            estimate; it waits 5 solves.
        refine_pose_guess: before a keyframe enters iSAM2, refine its pose guess against the
            landmarks already solved or staged (pose only, robust Gauss-Newton; kept only if it
            lowers the robust cost; needs 10 such observations). iSAM2 linearises a new pose
            once at its guess and takes one step, and sightings are gated at the guess, so a
            poor guess (a front end's VO state, another scale) can leave it diverging. None (the
            default) refines every monocular guess, and a stereo one only when fewer than half
            of those landmarks reproject within `max_init_reprojection` of their sightings (the
            gate would refuse most of them): a stereo keyframe that starts close to the map is
            placed well by its first step, and relinearised less when left as it is.
        extra_iterations: extra iSAM2 update() calls after each keyframe (0 = one update).
        evaluate_error: ask iSAM2 for the error before and after each update (costs time).
        loop_pose_graph_translation, loop_pose_graph_rotation_deg: a loop whose correction (how
            far its relative pose moves the newer keyframe from its estimate) exceeds either (m,
            degrees) should go through the pose-graph route
            (`Isam2Backend.correct_loop_with_pose_graph`); a smaller one is closed incrementally
            (`add_loop`, `fuse_landmarks`). See `Isam2Backend.loop_needs_pose_graph`.
        loop_settle_solves: after an update that closes a loop, the outlier test waits this
            many solves (the loop's update included): one step from the drifted estimate leaves
            residuals that would fail the test before the correction has settled.
        pose_graph_min_shared: keyframes sharing at least this many landmarks get an edge in the
            keyframes' pose graph (consecutive keyframes always get one).
        pose_graph_rot_sigma, pose_graph_trans_sigma: sigmas (rad, m) of a pose-graph edge
            between keyframes sharing `pose_graph_min_shared` landmarks, scaled by
            sqrt(min_shared / shared) for more; consecutive keyframes sharing fewer get the
            odometry sigmas.
    """

    mode: Literal["stereo", "mono"] = "stereo"
    pixel_sigma: float = 1.0
    robust: RobustKernel = "huber"
    robust_k: float = 2.0
    relinearize_rotation: float = 0.01
    relinearize_translation: float = 0.01
    relinearize_landmark: float = 0.01
    relinearize_threshold: float | None = None
    relinearize_skip: int = 1
    partial_relinearization_check: bool = True
    factorization: Literal["cholesky", "qr"] = "cholesky"
    optimizer: Literal["gauss_newton", "dogleg"] = "gauss_newton"
    fixed_lag: int | None = None
    confirm_keyframes: int = 1
    confirm_window: int = 2
    min_disparity: float = 0.5
    max_depth: float = 200.0
    far_as_mono: bool = True
    max_init_reprojection: float = 50.0
    mono_min_views: int = 3
    mono_min_parallax_deg: float = 1.5
    prior_rot_sigma: float = 1e-6
    prior_trans_sigma: float = 1e-6
    scale_prior_sigma: float = 1e-3
    min_pose_observations: int = 6
    odometry_rot_sigma: float = 0.05
    odometry_trans_sigma: float = 0.5
    outlier_chi2_stereo: float | None = 7.815
    outlier_chi2_mono: float | None = 5.991
    outlier_check_delay_stereo: int = 0
    outlier_check_delay_mono: int = 5
    refine_pose_guess: bool | None = None
    extra_iterations: int = 0
    evaluate_error: bool = False
    loop_pose_graph_translation: float = 1.0
    loop_pose_graph_rotation_deg: float = 5.0
    loop_settle_solves: int = 3
    pose_graph_min_shared: int = 15
    pose_graph_rot_sigma: float = 0.01
    pose_graph_trans_sigma: float = 0.05

    def __post_init__(self) -> None:
        if self.mode not in ("stereo", "mono"):
            raise ConfigError(f"mode must be 'stereo' or 'mono', got {self.mode!r}")
        if self.robust not in ("huber", "cauchy", "tukey", "none"):
            raise ConfigError(f"unknown robust kernel {self.robust!r}")
        if self.factorization not in ("cholesky", "qr"):
            raise ConfigError(
                f"factorization must be 'cholesky' or 'qr', got {self.factorization!r}"
            )
        if self.optimizer not in ("gauss_newton", "dogleg"):
            raise ConfigError(
                f"optimizer must be 'gauss_newton' or 'dogleg', got {self.optimizer!r}"
            )
        if self.pixel_sigma <= 0 or self.robust_k <= 0:
            raise ConfigError("pixel_sigma and robust_k must be positive")
        if self.fixed_lag is not None and self.fixed_lag < 2:
            raise ConfigError(f"fixed_lag must be >= 2 keyframes or None, got {self.fixed_lag}")
        if self.confirm_keyframes not in (1, 2):
            raise ConfigError(f"confirm_keyframes must be 1 or 2, got {self.confirm_keyframes}")
        if self.confirm_window < 1:
            raise ConfigError(f"confirm_window must be >= 1 keyframe, got {self.confirm_window}")
        if self.mono_min_views < 1:
            raise ConfigError("mono_min_views must be >= 1")
        thresholds = [self.relinearize_rotation, self.relinearize_translation]
        thresholds.append(self.relinearize_landmark)
        if self.relinearize_threshold is not None:
            thresholds.append(self.relinearize_threshold)
        if not all(t > 0 for t in thresholds):
            raise ConfigError("relinearisation thresholds must be positive")
        if self.relinearize_skip < 1:
            raise ConfigError("relinearize_skip must be >= 1")
        if min(self.outlier_check_delay_stereo, self.outlier_check_delay_mono) < 0:
            raise ConfigError("outlier check delays must be >= 0 solves")
        loop_limits = (self.loop_pose_graph_translation, self.loop_pose_graph_rotation_deg)
        if not all(v > 0 for v in loop_limits):
            raise ConfigError("loop_pose_graph_translation and _rotation_deg must be positive")
        if self.loop_settle_solves < 0:
            raise ConfigError("loop_settle_solves must be >= 0")
        if self.pose_graph_min_shared < 1:
            raise ConfigError("pose_graph_min_shared must be >= 1 landmarks")
        if not (self.pose_graph_rot_sigma > 0 and self.pose_graph_trans_sigma > 0):
            raise ConfigError("pose_graph_rot_sigma and pose_graph_trans_sigma must be positive")

    @classmethod
    def preset(cls, name: str) -> BackendConfig:
        """The named preset: a key of :data:`PRESETS` ('default', 'kitti', 'euroc', ...)."""
        return lookup_preset(PRESETS, name, "back-end")


PRESETS: dict[str, Callable[[], BackendConfig]] = {
    "default": BackendConfig,
    "kitti": lambda: BackendConfig(
        min_disparity=1.0, max_depth=120.0, pixel_sigma=1.0, relinearize_skip=5
    ),
    "euroc": lambda: BackendConfig(min_disparity=1.0, max_depth=40.0, pixel_sigma=1.0),
    "mono": lambda: BackendConfig(mode="mono"),
    "fixed_lag": lambda: BackendConfig(fixed_lag=20),
}
"""Preset name -> factory returning the :class:`BackendConfig`."""
