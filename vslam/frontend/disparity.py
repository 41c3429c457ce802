"""Online estimate of a constant disparity offset: stereo self-calibration from motion.

A rectification error as real rigs have it (a principal point or a right-camera extrinsic
slightly off) adds a constant `c` pixels to every measured disparity uL - uR. Depth Z = f b / d
is then wrong by a factor that grows with Z, so far points drag the metric scale of the whole
trajectory: -1 px on KITTI makes paths about 5 % too long.

A constant offset is observable from motion. Between two keyframes a and b, points triangulated
with the right offset move rigidly: one pose maps every point of a onto its measurement in b. With
a wrong offset near and far points disagree on the translation (the depth error is relative, and
grows with depth), so no pose fits them all. For a pair, the offset is the argmin of the robust
stereo reprojection cost after the relative pose is re-fitted at each candidate offset (both
ways, a to b and b to a, so neither keyframe's triangulation noise is favoured); a parabola
through the best grid value and its neighbours gives it to a fraction of the grid step, and the
cost's curvature and residual level its standard deviation. The applied correction is the
inverse-variance mean of the pairs' estimates once it differs from zero by more than
`significance` standard deviations (the larger of the formal one and the pairs' scatter), so a
well-calibrated rig keeps exactly its calibration.

The tracker applies the correction to every stereo match (uR - offset, so disparities grow by
`offset`) before anything triangulates or refines with it, and hands the estimator the raw
measurements of consecutive keyframes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam.config import Config, ConfigError
from vslam.geometry.camera import StereoCamera
from vslam.geometry.resection import refine_pose, stereo_residuals
from vslam.geometry.se3 import invert_se3
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = ["DisparityConfig", "DisparityOffsetEstimator", "PairEstimate"]


@dataclass(frozen=True)
class DisparityConfig(Config):
    """Online disparity-offset estimation.

    Attributes:
        enabled: estimate the offset and correct every stereo match with it.
        max_offset: largest offset searched and applied, px (either sign).
        coarse_step: spacing of the first pair's candidates over [-max_offset, max_offset], px.
        grid_step: spacing of the candidates the search walks over, px (later pairs start at
            the applied offset).
        max_points: a pair's cost uses at most this many observations (evenly chosen).
        settled_pairs, settled_sigma, settled_every: once this many pairs give an offset to
            within `settled_sigma` px, only every `settled_every`-th keyframe pair is measured
            (enough to follow a slow drift).
        min_points: a keyframe pair needs this many common stereo observations.
        min_translation_baselines: and its keyframes this far apart, in baselines (motion is
            what makes the offset observable).
        gross_residual: observations with a larger residual (px, any of uL, uR, v) at the
            applied offset are left out of the pair's cost (mismatches).
        max_residual: each observation's cost is truncated at this residual, px.
        huber_delta: Huber threshold of the cost, px.
        significance: the mean offset is applied once it is this many standard deviations from
            zero (until then the offset stays 0).
        outlier_sigmas: pair estimates this many of their standard deviations away from the
            mean of the others are left out of it.
        deadband: the applied offset changes only when the mean moves more than this, px.
        backfill_keyframes: while the back end holds at most this many keyframes, a change of
            the offset re-expresses their stereo measurements too (cheap while the map is
            small); later changes apply from the keyframe on.
    """

    enabled: bool = True
    max_offset: float = 3.0
    coarse_step: float = 0.5
    grid_step: float = 0.25
    max_points: int = 200
    settled_pairs: int = 5
    settled_sigma: float = 0.05
    settled_every: int = 5
    min_points: int = 40
    min_translation_baselines: float = 2.0
    gross_residual: float = 15.0
    max_residual: float = 3.0
    huber_delta: float = 1.0
    significance: float = 3.0
    outlier_sigmas: float = 4.0
    deadband: float = 0.02
    backfill_keyframes: int = 10

    def __post_init__(self) -> None:
        if not 0 < self.grid_step <= 0.5 * self.coarse_step <= 0.5 * self.max_offset:
            raise ConfigError("need 0 < grid_step <= coarse_step / 2 <= max_offset / 2")
        if self.max_points < self.min_points or self.settled_every < 1 or self.settled_pairs < 1:
            raise ConfigError("need max_points >= min_points, settled_every/_pairs >= 1")
        if self.min_points < 6 or self.backfill_keyframes < 0:
            raise ConfigError("min_points must be >= 6 and backfill_keyframes >= 0")
        if self.significance < 0 or not self.outlier_sigmas > 0:
            raise ConfigError("significance must be >= 0 and outlier_sigmas positive")
        if self.min_translation_baselines < 0 or self.deadband < 0:
            raise ConfigError("min_translation_baselines and deadband must be >= 0")
        if not 0 < self.max_residual <= self.gross_residual or not self.huber_delta > 0:
            raise ConfigError("need 0 < max_residual <= gross_residual and huber_delta > 0")


@dataclass(frozen=True)
class PairEstimate:
    """The offset one keyframe pair points to.

    Attributes:
        offset: px to add to raw disparities. points: observations in the cost.
        sigma: its standard deviation, px (residual variance over the cost's curvature).
    """

    offset: float
    points: int
    sigma: float


def _huber(r: FloatArray, k: float) -> FloatArray:
    a = np.abs(r)
    return np.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))


class DisparityOffsetEstimator:
    """Keeps the applied disparity offset and refines it from consecutive keyframes.

    Args:
        camera: the rectified stereo camera.
        config: estimation parameters.
    """

    def __init__(self, camera: StereoCamera, config: DisparityConfig | None = None) -> None:
        self.camera = camera
        self.config = config or DisparityConfig()
        self.offset = 0.0
        self.pairs: list[PairEstimate] = []
        self.sigma = np.inf  # standard deviation of the mean of the pairs, px
        self._calls = 0

    def correct(self, measurements: np.ndarray) -> FloatArray:
        """(N, 3) (uL, uR, v) px with the applied offset added to the disparity (uR - offset)."""
        out = np.array(measurements, dtype=np.float64, copy=True)
        if self.offset != 0.0:
            out[:, 1] -= self.offset
        return out

    def raw(self, corrected: np.ndarray) -> FloatArray:
        """Inverse of `correct` at the applied offset."""
        out = np.array(corrected, dtype=np.float64, copy=True)
        if self.offset != 0.0:
            out[:, 1] += self.offset
        return out

    def _pair_cost(
        self, offset: float, raw_a: FloatArray, raw_b: FloatArray, a_from_b: FloatArray
    ) -> float:
        cam, k = self.camera, self.config.huber_delta
        meas_a, meas_b = raw_a.copy(), raw_b.copy()
        meas_a[:, 1] -= offset
        meas_b[:, 1] -= offset
        with np.errstate(divide="ignore", invalid="ignore"):
            pts_a, pts_b = cam.triangulate(meas_a), cam.triangulate(meas_b)
        ok = np.isfinite(pts_a).all(axis=1) & np.isfinite(pts_b).all(axis=1)
        ok &= (pts_a[:, 2] > 0) & (pts_b[:, 2] > 0)
        if ok.sum() < self.config.min_points:
            return np.inf
        cap = _huber(np.array([self.config.max_residual]), k)[0]
        cost = 0.0
        for pts, meas, pose in (
            (pts_a[ok], meas_b[ok], a_from_b),
            (pts_b[ok], meas_a[ok], invert_se3(a_from_b)),
        ):
            pose = refine_pose(pose, pts, meas, cam, 4, k)
            res, _ = stereo_residuals(invert_se3(pose), pts, meas, cam)
            # Truncated per observation: every point counts at every candidate, so no
            # candidate is favoured by which points pass a threshold.
            cost += float(np.minimum(_huber(res, k).sum(axis=1), 3 * cap).sum())
        return cost

    def add_pair(
        self,
        raw_a: np.ndarray,
        raw_b: np.ndarray,
        a_from_b: np.ndarray,
    ) -> PairEstimate | None:
        """Estimate the offset from one keyframe pair and update the applied offset.

        Args:
            raw_a, raw_b: (N, 3) uncorrected (uL, uR, v) px of the same N landmarks in keyframes
                a and b (rows with NaN are dropped).
            a_from_b: (4, 4) current estimate of keyframe b's pose in keyframe a's frame.
        Returns:
            The pair's estimate, or None when the pair cannot tell (too few points, too little
            motion, or a minimum at the edge of the search range).
        """
        cfg, cam = self.config, self.camera
        self._calls += 1
        settled = len(self.pairs) >= cfg.settled_pairs and self.sigma <= cfg.settled_sigma
        if settled and self._calls % cfg.settled_every:
            return None
        raw_a = np.asarray(raw_a, dtype=np.float64).reshape(-1, 3)
        raw_b = np.asarray(raw_b, dtype=np.float64).reshape(-1, 3)
        a_from_b = np.asarray(a_from_b, dtype=np.float64)
        if np.linalg.norm(a_from_b[:3, 3]) < cfg.min_translation_baselines * cam.baseline:
            return None
        good = np.isfinite(raw_a).all(axis=1) & np.isfinite(raw_b).all(axis=1)
        raw_a, raw_b = raw_a[good], raw_b[good]
        if raw_a.shape[0] < cfg.min_points:
            return None
        # Gross outliers at the applied offset (far beyond what an offset can explain) are out.
        meas_a, meas_b = self.correct(raw_a), self.correct(raw_b)
        with np.errstate(divide="ignore", invalid="ignore"):
            pts_a = cam.triangulate(meas_a)
        front = np.isfinite(pts_a).all(axis=1) & (pts_a[:, 2] > 0)
        if front.sum() < cfg.min_points:
            return None
        pose = refine_pose(a_from_b, pts_a[front], meas_b[front], cam, 6, cfg.huber_delta)
        res, _ = stereo_residuals(invert_se3(pose), pts_a[front], meas_b[front], cam)
        keep = np.flatnonzero(front)[np.abs(res).max(axis=1) < cfg.gross_residual]
        if keep.size < cfg.min_points:
            return None
        if keep.size > cfg.max_points:  # evenly over the rows: the cost's time is per point
            keep = keep[np.linspace(0, keep.size - 1, cfg.max_points).astype(np.int64)]
        raw_a, raw_b = raw_a[keep], raw_b[keep]
        memo: dict[int, float] = {}

        def cost(step: int) -> float:  # the cost at offset step * grid_step
            if step not in memo:
                memo[step] = self._pair_cost(step * cfg.grid_step, raw_a, raw_b, pose)
            return memo[step]

        limit = int(np.floor(cfg.max_offset / cfg.grid_step + 1e-9))
        if self.pairs:  # start at the applied offset
            best = int(np.clip(round(self.offset / cfg.grid_step), -limit, limit))
        else:  # no estimate yet: coarse over the whole range first
            stride = int(round(cfg.coarse_step / cfg.grid_step))
            best = min(range(-limit, limit + 1, stride), key=cost)
        for _ in range(2 * limit + 1):  # walk downhill to a minimum of three neighbours
            step = min(
                (best - 1, best, best + 1), key=lambda k: cost(k) if abs(k) <= limit else np.inf
            )
            if step == best:
                break
            best = step
        if abs(best) >= limit or not np.isfinite(cost(best)):
            return None  # at the edge of the range: not a minimum this pair can vouch for
        c0, c1, c2 = cost(best - 1), cost(best), cost(best + 1)
        curvature = (c0 - 2 * c1 + c2) / cfg.grid_step**2  # of the cost in (residual px)^2 / 2
        if not curvature > 0:
            return None
        shift = 0.5 * (c0 - c2) / (c0 - 2 * c1 + c2) * cfg.grid_step
        # Residual variance per component from the minimum cost (2 directions x 3 components).
        residual_var = max(2.0 * c1 / (6.0 * keep.size), 1e-4)
        sigma = float(np.sqrt(residual_var / curvature))
        estimate = PairEstimate(float(best * cfg.grid_step + shift), int(keep.size), sigma)
        self.pairs.append(estimate)
        self._update()
        return estimate

    def _update(self) -> None:
        """The applied offset from every pair estimate so far (see the module docstring)."""
        cfg = self.config
        est = np.array([p.offset for p in self.pairs])
        sig = np.array([p.sigma for p in self.pairs])
        w = 1.0 / sig**2
        keep = np.ones(est.shape[0], bool)
        if est.shape[0] >= 3:
            for i in range(est.shape[0]):
                others = np.arange(est.shape[0]) != i
                mean_others = np.sum(w[others] * est[others]) / np.sum(w[others])
                keep[i] = abs(est[i] - mean_others) <= cfg.outlier_sigmas * sig[i]
            if keep.sum() < 2:
                keep[:] = True
        mean = float(np.sum(w[keep] * est[keep]) / np.sum(w[keep]))
        sigma = float(np.sqrt(1.0 / np.sum(w[keep])))
        if keep.sum() >= 3:  # the pairs' scatter, when it says the formal sigmas are too small
            scatter = float(np.std(est[keep], ddof=1) / np.sqrt(keep.sum()))
            sigma = max(sigma, scatter)
        self.sigma = sigma
        target = mean if abs(mean) > cfg.significance * sigma else 0.0
        target = float(np.clip(target, -cfg.max_offset, cfg.max_offset))
        if abs(target - self.offset) > cfg.deadband:
            logger.debug(
                "disparity offset %.3f -> %.3f px (sigma %.3f)", self.offset, target, sigma
            )
            self.offset = target

    @property
    def num_pairs(self) -> int:
        """Keyframe pairs that gave an estimate so far."""
        return len(self.pairs)

    def record(self) -> dict[str, Any]:
        """JSON-ready state: enabled, the applied offset and its sigma (px), pairs measured."""
        sigma = float(self.sigma) if np.isfinite(self.sigma) else None
        return {
            "enabled": bool(self.config.enabled),
            "disparity_offset_px": round(float(self.offset), 4),
            "sigma_px": None if sigma is None else round(sigma, 4),
            "pairs": self.num_pairs,
        }

    def history(self) -> NDArray[np.float64]:
        """(P, 3) rows (offset px, points, sigma px) of every pair estimate so far."""
        return np.array([[p.offset, p.points, p.sigma] for p in self.pairs]).reshape(-1, 3)
