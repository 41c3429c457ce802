"""Camera pose from 2D-3D matches: P3P RANSAC, then stereo reprojection refinement.

``cv2.solvePnPRansac`` (P3P minimal solver, adaptive iteration count) gives an initial pose and
inlier set from the left-image observations; a small Gauss-Newton with a Huber kernel then
minimises the stereo reprojection error (uL, uR, v where the right match exists, (uL, v)
otherwise) over the inliers, and the inliers are re-classified with the refined pose.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vslam.frontend.config import FrontendConfig
from vslam.geometry.camera import StereoCamera
from vslam.geometry.resection import measurement_errors, refine_pose
from vslam.geometry.se3 import invert_se3, make_se3
from vslam.types import FloatArray

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PoseEstimate:
    """Result of :func:`estimate_pose`.

    Attributes:
        world_from_cam: (4, 4) float64 estimated pose (the prior when ``success`` is False).
        inliers: (N,) bool, measurement consistent with the pose.
        num_inliers: ``inliers.sum()``.
        success: enough inliers were found.
    """

    world_from_cam: FloatArray
    inliers: NDArray[np.bool_]
    num_inliers: int
    success: bool


def pnp_ransac(
    points_world: np.ndarray,
    pixels: np.ndarray,
    stereo: StereoCamera,
    config: FrontendConfig,
) -> tuple[FloatArray | None, NDArray[np.bool_]]:
    """P3P RANSAC on left-image observations.

    Args:
        points_world: (N, 3) metres. pixels: (N, 2) px.
        stereo: camera (left intrinsics used). config: ``ransac_*`` fields.
    Returns:
        (4, 4) ``world_from_cam`` or None on failure, and the (N,) bool RANSAC inlier mask.
    """
    n = points_world.shape[0]
    inl = np.zeros(n, bool)
    if n < 4:
        return None, inl
    cv2.setRNGSeed(int(config.ransac_seed))
    obj = np.ascontiguousarray(points_world, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            obj,
            img,
            stereo.left.K,
            None,
            iterationsCount=int(config.ransac_iterations),
            reprojectionError=float(config.ransac_reproj_threshold),
            confidence=float(config.ransac_confidence),
            flags=cv2.SOLVEPNP_P3P,
        )
    except cv2.error as exc:  # degenerate configurations
        logger.debug("solvePnPRansac failed: %s", exc)
        return None, inl
    if not ok or idx is None or rvec is None or not np.isfinite(tvec).all():
        return None, inl
    inl[idx.reshape(-1)] = True
    R, _ = cv2.Rodrigues(rvec)
    cam_from_world = make_se3(R, tvec.reshape(3))
    return invert_se3(cam_from_world), inl


def estimate_pose(
    points_world: np.ndarray,
    measurements: np.ndarray,
    stereo: StereoCamera,
    config: FrontendConfig,
    prior_world_from_cam: np.ndarray | None = None,
) -> PoseEstimate:
    """Robust pose: P3P RANSAC on (uL, v), stereo refinement on inliers, re-classification.

    Args:
        points_world: (N, 3) landmark positions, metres.
        measurements: (N, 3) (uL, uR, v) px; uR may be NaN (monocular observation). A (N, 2)
            array of (u, v) is accepted too.
        stereo: rectified stereo camera.
        config: ``ransac_*``, ``min_inliers``, ``refine_*``, ``huber_delta``.
        prior_world_from_cam: (4, 4) fallback pose (returned on failure; also tried as the
            starting point of the refinement when RANSAC fails).
    Returns:
        :class:`PoseEstimate`; outliers are False in ``inliers``.
    """
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    meas = np.asarray(measurements, dtype=np.float64)
    if meas.ndim == 2 and meas.shape[1] == 2:
        meas = np.stack([meas[:, 0], np.full(meas.shape[0], np.nan), meas[:, 1]], axis=1)
    meas = meas.reshape(-1, 3)
    n = pts.shape[0]
    prior = None if prior_world_from_cam is None else np.asarray(prior_world_from_cam, float)
    fallback = prior if prior is not None else np.eye(4)
    fail = PoseEstimate(fallback.copy(), np.zeros(n, bool), 0, False)
    good = np.isfinite(pts).all(axis=1) & np.isfinite(meas[:, [0, 2]]).all(axis=1)
    if good.sum() < max(4, config.min_inliers):
        return fail
    gi = np.flatnonzero(good)
    pose, inl_g = pnp_ransac(pts[gi], meas[gi][:, [0, 2]], stereo, config)
    if pose is None or inl_g.sum() < config.min_inliers:
        if prior is None:
            return fail
        # Fall back on the motion prior: accept it if enough observations agree after refinement.
        pose = prior
        inl_g = measurement_errors(prior, pts[gi], meas[gi], stereo) < 4 * config.refine_threshold
        if inl_g.sum() < config.min_inliers:
            return fail
    inliers = np.zeros(n, bool)
    inliers[gi[inl_g]] = True
    for it in range(2):
        iters = config.refine_iterations if it == 0 else max(2, config.refine_iterations // 2)
        pose = refine_pose(pose, pts[inliers], meas[inliers], stereo, iters, config.huber_delta)
        err = np.full(n, np.inf)
        err[gi] = measurement_errors(pose, pts[gi], meas[gi], stereo)
        new_inliers = err < config.refine_threshold
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
        if inliers.sum() < config.min_inliers:
            break
    num = int(inliers.sum())
    if num < config.min_inliers or not np.isfinite(pose).all():
        return PoseEstimate(fallback.copy(), inliers, num, False)
    return PoseEstimate(pose, inliers, num, True)
