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
from vslam.geometry.se3 import invert_se3, make_se3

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

    world_from_cam: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    num_inliers: int
    success: bool


def so3_exp(omega: np.ndarray) -> NDArray[np.float64]:
    """(3, 3) rotation from a rotation vector (3,) rad (Rodrigues)."""
    w = np.asarray(omega, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-10:
        return np.eye(3) + W
    a = np.sin(theta) / theta
    b = (1.0 - np.cos(theta)) / (theta * theta)
    return np.eye(3) + a * W + b * (W @ W)


def stereo_residuals(
    cam_from_world: np.ndarray,
    points_world: np.ndarray,
    measurements: np.ndarray,
    stereo: StereoCamera,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Stereo reprojection residuals (predicted - measured).

    Args:
        cam_from_world: (4, 4).
        points_world: (N, 3) metres.
        measurements: (N, 3) (uL, uR, v) px; NaN uR marks a monocular observation.
        stereo: rectified stereo camera.
    Returns:
        residuals (N, 3) px with 0 in the uR column for monocular rows (inf rows behind the
        camera), and the (N, 3) camera-frame points.
    """
    pc = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    c = stereo.left
    uL = c.fx * pc[:, 0] / zs + c.cx
    v = c.fy * pc[:, 1] / zs + c.cy
    uR = uL - c.fx * stereo.baseline / zs
    res = np.stack([uL - measurements[:, 0], uR - measurements[:, 1], v - measurements[:, 2]], 1)
    res[~np.isfinite(measurements[:, 1]), 1] = 0.0
    res[~front] = np.inf
    return res, pc


def measurement_errors(
    world_from_cam: np.ndarray,
    points_world: np.ndarray,
    measurements: np.ndarray,
    stereo: StereoCamera,
) -> NDArray[np.float64]:
    """(N,) float64 largest absolute stereo reprojection residual per observation, px."""
    res, _ = stereo_residuals(invert_se3(world_from_cam), points_world, measurements, stereo)
    return np.abs(res).max(axis=1)


def refine_pose(
    world_from_cam: np.ndarray,
    points_world: np.ndarray,
    measurements: np.ndarray,
    stereo: StereoCamera,
    iterations: int = 6,
    huber_delta: float = 1.0,
) -> NDArray[np.float64]:
    """Gauss-Newton refinement of the stereo reprojection error with a Huber kernel.

    The update is a left perturbation of ``cam_from_world``: ``exp(xi) @ cam_from_world`` with
    xi = (rotation vector, translation).

    Args:
        world_from_cam: (4, 4) initial pose.
        points_world: (N, 3) metres (fixed).
        measurements: (N, 3) (uL, uR, v) px; NaN uR = monocular observation.
        stereo: rectified stereo camera.
        iterations: maximum Gauss-Newton iterations (stops early on a tiny update).
        huber_delta: Huber threshold per residual component, px.
    Returns:
        (4, 4) refined ``world_from_cam`` (the input when the problem is degenerate).
    """
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    meas = np.asarray(measurements, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] < 3:
        return np.asarray(world_from_cam, dtype=np.float64)
    T = invert_se3(world_from_cam)
    c = stereo.left
    fx, fy = c.fx, c.fy
    has_r = np.isfinite(meas[:, 1])
    for _ in range(max(0, iterations)):
        res, pc = stereo_residuals(T, pts, meas, stereo)
        front = np.isfinite(res).all(axis=1)
        if front.sum() < 3:
            break
        r = res[front]
        p = pc[front]
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        iz = 1.0 / z
        xz, yz = x * iz, y * iz
        xrz = xz - stereo.baseline * iz
        n = p.shape[0]
        # Analytic Jacobian of (uL, uR, v) w.r.t. the left perturbation xi = (omega, nu).
        J = np.empty((n, 3, 6))
        J[:, 0, 0] = -fx * xz * yz
        J[:, 0, 1] = fx * (1.0 + xz * xz)
        J[:, 0, 2] = -fx * yz
        J[:, 0, 3] = fx * iz
        J[:, 0, 4] = 0.0
        J[:, 0, 5] = -fx * xz * iz
        J[:, 1, 0] = -fx * xrz * yz
        J[:, 1, 1] = fx * (1.0 + xrz * xz)
        J[:, 1, 2] = -fx * yz
        J[:, 1, 3] = fx * iz
        J[:, 1, 4] = 0.0
        J[:, 1, 5] = -fx * xrz * iz
        J[:, 2, 0] = -fy * (1.0 + yz * yz)
        J[:, 2, 1] = fy * xz * yz
        J[:, 2, 2] = fy * xz
        J[:, 2, 3] = 0.0
        J[:, 2, 4] = fy * iz
        J[:, 2, 5] = -fy * yz * iz
        a = np.abs(r)
        w = np.where(a <= huber_delta, 1.0, huber_delta / np.maximum(a, 1e-12))
        w[~has_r[front], 1] = 0.0
        Jf = J.reshape(-1, 6)
        wf = w.reshape(-1)
        Jw = Jf * wf[:, None]
        H = Jw.T @ Jf
        g = Jw.T @ r.reshape(-1)
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(delta).all():
            break
        T = make_se3(so3_exp(delta[:3]), delta[3:]) @ T
        if np.linalg.norm(delta[:3]) < 1e-7 and np.linalg.norm(delta[3:]) < 1e-6:
            break
    return invert_se3(T)


def pnp_ransac(
    points_world: np.ndarray,
    pixels: np.ndarray,
    stereo: StereoCamera,
    config: FrontendConfig,
) -> tuple[NDArray[np.float64] | None, NDArray[np.bool_]]:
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
