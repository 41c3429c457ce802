"""Front-end parameters: one frozen dataclass with named presets per dataset family."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from vslam.config import Config, ConfigError, lookup_preset
from vslam.frontend.disparity import DisparityConfig
from vslam.frontend.local_map import LocalMapConfig


@dataclass(frozen=True)
class MoverConfig(Config):
    """Detection and tracking of independently moving objects (``movers.py``).

    Attributes:
        enabled: run the detector after every tracked frame.
        pixel_sigma: measurement noise of uL and v, px.
        disparity_sigma: measurement noise of uR (the disparity), px.
        gate_chi2: a point moves when its world displacement between two frames exceeds this
            squared Mahalanobis distance (3 degrees of freedom) under its stereo noise; the
            same threshold says a point fits a rigid motion.
        min_displacement: m; smaller world displacements never count as moving.
        min_points: fewest points that make (or keep) an object.
        sample_radius: m, the largest spread of one RANSAC sample (objects are compact).
        cluster_link: m, points of one object are linked when closer than this (plus their depth
            noise), so two objects with the same motion far apart stay two.
        ransac_iterations: samples per search for a new motion.
        max_new_objects: searches for a new motion per frame.
        track_radius: m, a new object continues a missed track whose predicted centroid is
            this near.
        max_missed: frames a track is kept without support before it is retired.
        min_hits: frames of support before an object is reported.
        velocity_smoothing: weight of the newest velocity in the exponential average.
        target_points: corners kept per object; fewer make the detector look for new ones in
            the object's image region.
        mask_margin: px around an object's points where no new landmark is made.
        ego_guard: check that the ego-motion RANSAC did not lock onto a mover (a second RANSAC
            on its outliers; the hypothesis nearer the motion prior is the ego motion).
        ego_min_fraction: the outliers must be at least this fraction of the inliers to test.
        ego_translation_tol: m, plus ``ego_relative_tol`` times the predicted step: a pose this
            far from the prior is a surprise.
        ego_rotation_tol_deg: degrees, the same for rotation.
        seed: seeds every RANSAC (with the frame index).
    """

    enabled: bool = False
    pixel_sigma: float = 0.5
    disparity_sigma: float = 0.5
    gate_chi2: float = 16.0
    min_displacement: float = 0.03
    min_points: int = 6
    sample_radius: float = 2.0
    cluster_link: float = 1.0
    ransac_iterations: int = 40
    max_new_objects: int = 6
    track_radius: float = 2.0
    max_missed: int = 5
    min_hits: int = 3
    velocity_smoothing: float = 0.3
    target_points: int = 60
    mask_margin: float = 6.0
    ego_guard: bool = True
    ego_min_fraction: float = 0.2
    ego_translation_tol: float = 0.03
    ego_relative_tol: float = 0.3
    ego_rotation_tol_deg: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("pixel_sigma", "disparity_sigma", "gate_chi2", "sample_radius")
        positive += ("cluster_link", "track_radius", "ego_rotation_tol_deg")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"movers.{name} must be > 0, got {getattr(self, name)}")
        if self.min_points < 3:
            raise ConfigError(f"movers.min_points must be >= 3, got {self.min_points}")
        if self.ransac_iterations < 1 or self.max_new_objects < 0 or self.max_missed < 0:
            raise ConfigError("movers: ransac_iterations >= 1, max_new_objects, max_missed >= 0")
        if self.min_hits < 1 or self.target_points < self.min_points:
            raise ConfigError("movers: min_hits >= 1 and target_points >= min_points")
        if not 0 < self.velocity_smoothing <= 1:
            raise ConfigError(
                f"movers.velocity_smoothing must be in (0, 1], got {self.velocity_smoothing}"
            )
        if self.min_displacement < 0 or self.mask_margin < 0 or self.ego_min_fraction < 0:
            raise ConfigError("movers: min_displacement, mask_margin, ego_min_fraction >= 0")
        if self.ego_translation_tol <= 0 or self.ego_relative_tol < 0:
            raise ConfigError("movers: ego_translation_tol > 0 and ego_relative_tol >= 0")


@dataclass(frozen=True)
class FrontendConfig(Config):
    """All parameters of the stereo visual-odometry front end.

    Pixels are in the (rectified) image; metres and degrees where stated.

    Feature detection (``features.py``):
        grid_rows, grid_cols: bucketing grid; ``None`` sizes it to the image with cells of about
            ``cell_size`` px.
        cell_size: target cell edge for the automatic grid, px.
        per_cell: k strongest corners kept per grid cell.
        fast_threshold: FAST intensity threshold (0-255).
        min_fast_threshold: a retry threshold for low-contrast images (0 disables the retry).
        max_features: cap on the corners detected in one call.
        min_distance: radius non-maximum suppression between corners and around existing
            (tracked) features, px.
        border: corners closer than this to the image border are dropped, px.

    Stereo matching (``stereo.py``):
        min_disparity, max_disparity: accepted disparity range (min_disparity, max_disparity], px.
        max_row_diff: accepted |v_right - v_left|, px.
        stereo_win, stereo_levels: KLT window (odd, px) and pyramid levels for left -> right.
        stereo_lr_threshold: left-right consistency: the right match tracked back must land within
            this distance of the left corner, px.
        stereo_levels_tracked: pyramid levels when matching tracked landmarks, whose disparity is
            predicted from their depth (so a shallow pyramid suffices).
        stereo_lr_check_tracked: run the left-right check for tracked landmarks too (their uR is
            also gated by the pose refinement's reprojection test).

    Temporal tracking (``tracking.py``):
        klt_win, klt_levels: KLT window and pyramid levels (levels are used with the pose-predicted
            initial flow, so few are needed).
        klt_levels_wide: pyramid levels of the fallback search (zero initial flow) tried once when
            tracking with the motion prior fails (start-up, sudden motion changes).
        wide_retry: enable that fallback.
        klt_iterations, klt_epsilon: KLT termination criteria.
        fb_threshold: forward-backward check distance, px (``<= 0`` disables the backward pass).
        klt_min_eig: KLT minimum eigenvalue threshold (textureless patches are dropped).

    Pose (``pose.py``):
        ransac_reproj_threshold: RANSAC inlier threshold on the left image, px.
        ransac_confidence, ransac_iterations: RANSAC confidence and iteration cap.
        min_inliers: fewer inliers than this means tracking is lost.
        refine_iterations: Gauss-Newton iterations of the final (stereo) reprojection refinement.
        refine_threshold: inlier threshold after refinement (per measurement row), px.
        huber_delta: Huber kernel width for the refinement, px.
        ransac_seed: seed for ``cv2.setRNGSeed`` before every RANSAC (repeatable runs).
        stereo_every_frame: also stereo-match tracked landmarks in non-keyframes and use (uL, uR, v)
            in their refinement (off by default: README's benchmarks say why). Keyframes are always
            refined on (uL, uR, v).

    Map / landmarks:
        min_landmark_depth, max_landmark_depth: accepted triangulated depth, m (``max`` of ``None``
            means ``max_depth_baselines * baseline``).
        max_depth_baselines: default maximum depth in baselines.
        min_init_landmarks: a (re)initialisation needs at least this many triangulated points.
        landmark_fusion: refine a landmark's world position by averaging its stereo triangulations
            from later keyframes (information-weighted in inverse depth).

    Keyframes (``keyframes.py``):
        kf_min_tracked_ratio: new keyframe when tracked / landmarks-at-last-keyframe drops below.
        kf_min_tracked: new keyframe when fewer landmarks than this are tracked.
        kf_max_translation: metres since the last keyframe.
        kf_max_rotation_deg: degrees since the last keyframe.
        kf_max_gap: frames since the last keyframe.

    Misc:
        num_threads: ``cv2.setNumThreads`` value applied by the tracker (``None`` leaves it).
        max_lost_retrack: after a lost frame, try re-tracking the last good frame's landmarks for
            this many frames before starting a new map segment.

    Local map (``local_map.py``):
        local_map: how keyframes search the covisible keyframes' landmarks KLT lost.

    Moving objects (``movers.py``):
        movers: finding, tracking and masking independently moving objects.

    Stereo self-calibration (``disparity.py``):
        disparity: online estimate of a constant disparity offset (a rectification error) and
            the correction of every stereo match by it.
    """

    # features
    grid_rows: int | None = None
    grid_cols: int | None = None
    cell_size: int = 40
    per_cell: int = 10
    fast_threshold: int = 12
    min_fast_threshold: int = 7
    max_features: int = 2000
    min_distance: float = 6.0
    border: int = 8
    # stereo
    min_disparity: float = 1.0
    max_disparity: float = 200.0
    max_row_diff: float = 1.0
    stereo_win: int = 9
    stereo_levels: int = 4
    stereo_lr_threshold: float = 0.5
    stereo_levels_tracked: int = 1
    stereo_lr_check_tracked: bool = True
    # tracking
    klt_win: int = 9
    klt_levels: int = 2
    klt_levels_wide: int = 4
    wide_retry: bool = True
    klt_iterations: int = 20
    klt_epsilon: float = 0.03
    fb_threshold: float = 1.0
    klt_min_eig: float = 1e-3
    # pose
    ransac_reproj_threshold: float = 2.0
    ransac_confidence: float = 0.999
    ransac_iterations: int = 200
    min_inliers: int = 15
    refine_iterations: int = 6
    refine_threshold: float = 2.0
    huber_delta: float = 1.0
    ransac_seed: int = 0
    stereo_every_frame: bool = False
    # map
    min_landmark_depth: float = 0.1
    max_landmark_depth: float | None = None
    max_depth_baselines: float = 150.0
    min_init_landmarks: int = 30
    landmark_fusion: bool = True
    # keyframes
    kf_min_tracked_ratio: float = 0.6
    kf_min_tracked: int = 150
    kf_max_translation: float = 3.0
    kf_max_rotation_deg: float = 10.0
    kf_max_gap: int = 10
    # misc
    num_threads: int | None = None
    max_lost_retrack: int = 3
    # local map
    local_map: LocalMapConfig = field(default_factory=LocalMapConfig)
    # moving objects
    movers: MoverConfig = field(default_factory=MoverConfig)
    disparity: DisparityConfig = field(default_factory=DisparityConfig)

    def __post_init__(self) -> None:
        for name in ("stereo_win", "klt_win"):
            w = getattr(self, name)
            if w < 3 or w % 2 == 0:
                raise ConfigError(f"{name} must be an odd window size >= 3, got {w}")
        if self.per_cell < 1:
            raise ConfigError(f"per_cell must be >= 1, got {self.per_cell}")
        if self.cell_size < 8:
            raise ConfigError(f"cell_size must be >= 8 px, got {self.cell_size}")
        for name in ("grid_rows", "grid_cols"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"{name} must be >= 1 or None, got {v}")
        if not 0 <= self.min_disparity < self.max_disparity:
            raise ConfigError(
                f"need 0 <= min_disparity < max_disparity, got {self.min_disparity}, "
                f"{self.max_disparity}"
            )
        if not 0 < self.ransac_confidence < 1:
            raise ConfigError(f"ransac_confidence must be in (0, 1), got {self.ransac_confidence}")
        if self.min_inliers < 4:
            raise ConfigError(f"min_inliers must be >= 4 (P3P + check), got {self.min_inliers}")
        if not 0 <= self.kf_min_tracked_ratio <= 1:
            raise ConfigError(
                f"kf_min_tracked_ratio must be in [0, 1], got {self.kf_min_tracked_ratio}"
            )
        if self.kf_max_gap < 1:
            raise ConfigError(f"kf_max_gap must be >= 1, got {self.kf_max_gap}")

    def grid_shape(self, width: int, height: int) -> tuple[int, int]:
        """(rows, cols) of the bucketing grid for an image of ``width`` x ``height`` px."""
        rows = self.grid_rows or max(1, int(round(height / self.cell_size)))
        cols = self.grid_cols or max(1, int(round(width / self.cell_size)))
        return rows, cols

    def max_depth(self, baseline: float) -> float:
        """Largest accepted landmark depth, m, for a stereo rig with ``baseline`` m."""
        if self.max_landmark_depth is not None:
            return float(self.max_landmark_depth)
        return float(self.max_depth_baselines * baseline)

    @classmethod
    def preset(cls, name: str) -> FrontendConfig:
        """The named preset: a key of :data:`PRESETS` (``"kitti"``, ``"kitti_fast"``, ...)."""
        return lookup_preset(PRESETS, name, "front-end")

    @classmethod
    def kitti(cls) -> FrontendConfig:
        """KITTI odometry: 1241x376-ish, fast forward motion (~1 m/frame), 0.54 m baseline."""
        return cls(movers=MoverConfig(enabled=True, cluster_link=1.5, sample_radius=3.0))

    @classmethod
    def kitti_fast(cls) -> FrontendConfig:
        """KITTI with fewer features and keyframes (cheaper front end and back end)."""
        return cls.kitti().with_(per_cell=6, kf_min_tracked_ratio=0.45, kf_max_translation=5.0)

    @classmethod
    def euroc(cls) -> FrontendConfig:
        """EuRoC MAV: 752x480, 0.11 m baseline, indoor, fast rotations, motion blur."""
        return cls(
            cell_size=48,
            per_cell=8,
            fast_threshold=15,
            max_disparity=120.0,
            klt_win=15,
            klt_levels=3,
            stereo_win=15,
            stereo_levels=3,
            kf_min_tracked=100,
            kf_max_translation=0.5,
            kf_max_rotation_deg=15.0,
            kf_max_gap=15,
            max_depth_baselines=300.0,
        )

    @classmethod
    def synthetic(cls) -> FrontendConfig:
        """Rendered synthetic scenes: clean images, exact rectification."""
        return cls(
            fast_threshold=15,
            stereo_lr_threshold=0.3,
            max_row_diff=0.5,
            kf_min_tracked=60,
            min_init_landmarks=20,
            movers=MoverConfig(enabled=True, pixel_sigma=0.3, disparity_sigma=0.3),
        )


PRESETS: dict[str, Callable[[], FrontendConfig]] = {
    "default": FrontendConfig,
    "kitti": FrontendConfig.kitti,
    "kitti_fast": FrontendConfig.kitti_fast,
    "euroc": FrontendConfig.euroc,
    "synthetic": FrontendConfig.synthetic,
}
"""Preset name -> factory returning the :class:`FrontendConfig`."""
