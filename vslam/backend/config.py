"""Back-end configuration: a frozen dataclass with named presets."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

RobustKernel = Literal["huber", "cauchy", "tukey", "none"]


@dataclass(frozen=True)
class BackendConfig:
    """Parameters of the iSAM2 bundle-adjustment back end.

    Attributes:
        mode: "stereo" (GenericStereoFactor3D) or "mono" (GenericProjectionFactorCal3_S2).
        pixel_sigma: measurement standard deviation, pixels (each of uL, uR, v or u, v).
        robust: robust kernel applied to every projection factor.
        robust_k: kernel threshold in whitened units (multiples of pixel_sigma).
        relinearize_rotation: iSAM2 relinearises a pose whose rotation delta exceeds this (rad),
        relinearize_translation: or whose translation delta exceeds this (m),
        relinearize_landmark: and a landmark whose delta exceeds this (m). Looser translation and
            landmark thresholds (0.02 rad, 0.05 m, 0.05 m) measured 23-28 % faster on the
            200-keyframe circle at the same error, but 11 % worse than batch LM when the circle is
            revisited, 0.85 instead of 0.72 px on the real KITTI 00 BA (with its former 10 px
            observation gate), and they let iSAM2 meet indeterminate systems on long runs; hence
            0.01 for all by default.
        relinearize_threshold: if set, one threshold for every variable and dimension instead of
            the three above (e.g. 1e-5 to match batch exactly).
        relinearize_skip: relinearise every this many updates. In monocular mode the variables
            added in the last `relinearize_skip` updates are still relinearised at every update
            (iSAM2's noRelinKeys hold the rest): a new monocular landmark's depth is poorly known
            when it enters (its linear solution moved 5-9 m from the start on the real KITTI 00
            BA), and skipping them let the recent stretch's scale drift on a stale linearisation
            (every second frame with 5: 3.6 px and 24 rebuilds; now 0.47 px, 1 rebuild). GTSAM's
            fixed-lag smoother takes no such keys, so monocular fixed-lag runs relinearise every
            update (with a warning).
        partial_relinearization_check: iSAM2 checks for relinearisation only in the cliques the
            update touched (measured 25 % faster on the circle scene, same error). It skips the
            subtree under a clique that did not move, so a weakly seen landmark can stay about
            1e-4 m from the batch optimum; turn it off when iSAM2 must match batch exactly.
        factorization: "cholesky" or "qr". On monocular problems the scale of a stretch of
            keyframes is weakly determined (pose-Hessian eigenvalue 6e-4 against 1e12 for the
            gauge prior on KITTI 00's BA with every second frame), and Cholesky, which squares the
            condition number, then meets numerically indeterminate systems that a rebuild solves
            (6 recoveries on that run); QR had none on any of 12 variants of the real BA, at the
            same error, but took 1.4-2.9x as long on the denser ones (68 against 28 s on all 250
            frames), hence Cholesky by default, and a monocular solver switches to QR for the
            rest of the run after its first rebuild (`Isam2Backend.uses_qr`). Cholesky can also
            go wrong silently there: with relinearize_skip 5 on every second frame the recent
            frames' RMSE rose to 400 px before any exception; QR from the start gave 0.457 px.
        optimizer: "gauss_newton" or "dogleg".
        fixed_lag: number of keyframes kept in a sliding window (None = full smoothing).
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
            so the first step already places a new keyframe well, and testing at once measured
            best (KITTI 00 path, 400 keyframes, four seeds: 3-29 % lower mean pose error than
            after 5 solves in three). A monocular keyframe's residuals right after its first
            update still show its initial guess: on the real BA, testing at once removed 5.7 % of
            the measurements, 98 % of which fit the gate at the final estimate, and cut
            keyframes loose after a turn; after 5 solves 0.4 % are flagged.
        refine_pose_guess: before a keyframe enters iSAM2, refine its pose guess against the
            landmarks already solved (pose only, robust Gauss-Newton; kept only if it lowers the
            robust cost; needs 10 such observations). iSAM2 linearises a new pose once at its
            guess and takes one step, so a guess from another map (a front end's VO state,
            another scale) can leave it diverging: on the real KITTI 00 BA with every second
            frame and a 20-keyframe window, 139 px RMSE without it, 0.46 px with it. None (the
            default) refines in monocular mode only: stereo keyframes are placed well by their
            first step, and refining them measured 2-9 % higher final pose error (circle, KITTI
            00 path, fixed lag), as a pose that starts close to the map is relinearised less.
        extra_iterations: extra iSAM2 update() calls after each keyframe (0 = one update).
        evaluate_error: ask iSAM2 for the error before and after each update (costs time).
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

    def __post_init__(self) -> None:
        if self.mode not in ("stereo", "mono"):
            raise ValueError(f"mode must be 'stereo' or 'mono', got {self.mode!r}")
        if self.robust not in ("huber", "cauchy", "tukey", "none"):
            raise ValueError(f"unknown robust kernel {self.robust!r}")
        if self.factorization not in ("cholesky", "qr"):
            raise ValueError(
                f"factorization must be 'cholesky' or 'qr', got {self.factorization!r}"
            )
        if self.optimizer not in ("gauss_newton", "dogleg"):
            raise ValueError(
                f"optimizer must be 'gauss_newton' or 'dogleg', got {self.optimizer!r}"
            )
        if self.pixel_sigma <= 0 or self.robust_k <= 0:
            raise ValueError("pixel_sigma and robust_k must be positive")
        if self.fixed_lag is not None and self.fixed_lag < 2:
            raise ValueError(f"fixed_lag must be >= 2 keyframes or None, got {self.fixed_lag}")
        if self.mono_min_views < 1:
            raise ValueError("mono_min_views must be >= 1")
        thresholds = [self.relinearize_rotation, self.relinearize_translation]
        thresholds.append(self.relinearize_landmark)
        if self.relinearize_threshold is not None:
            thresholds.append(self.relinearize_threshold)
        if not all(t > 0 for t in thresholds):
            raise ValueError("relinearisation thresholds must be positive")
        if self.relinearize_skip < 1:
            raise ValueError("relinearize_skip must be >= 1")
        if min(self.outlier_check_delay_stereo, self.outlier_check_delay_mono) < 0:
            raise ValueError("outlier check delays must be >= 0 solves")

    def with_(self, **changes: object) -> BackendConfig:
        """A copy with some fields changed."""
        return replace(self, **changes)  # type: ignore[arg-type]

    @classmethod
    def preset(cls, name: str) -> BackendConfig:
        """Named presets: 'default', 'kitti', 'euroc', 'mono', 'fixed_lag'."""
        presets = {
            "default": cls(),
            "kitti": cls(min_disparity=1.0, max_depth=120.0, pixel_sigma=1.0, relinearize_skip=5),
            "euroc": cls(min_disparity=1.0, max_depth=40.0, pixel_sigma=1.0),
            "mono": cls(mode="mono"),
            "fixed_lag": cls(fixed_lag=20),
        }
        try:
            return presets[name]
        except KeyError:
            raise ValueError(
                f"unknown back-end preset {name!r}; choose one of {sorted(presets)}"
            ) from None
