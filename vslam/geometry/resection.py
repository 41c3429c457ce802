"""Pose-only refinement against known 3D points: stereo (uL, uR, v) and monocular (u, v)
reprojection residuals, and a small robust Gauss-Newton over the camera pose.

Used by the front end after P3P RANSAC and by the back end to refine a keyframe's pose guess
before it enters iSAM2.
"""

from __future__ import annotations

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import exp_se3, invert_se3
from vslam.types import FloatArray

__all__ = ["measurement_errors", "refine_pose", "stereo_residuals"]


def stereo_residuals(
    cam_from_world: np.ndarray,
    points_world: np.ndarray,
    measurements: np.ndarray,
    stereo: StereoCamera,
) -> tuple[FloatArray, FloatArray]:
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
) -> FloatArray:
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
) -> FloatArray:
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
        T = exp_se3(delta) @ T
        if np.linalg.norm(delta[:3]) < 1e-7 and np.linalg.norm(delta[3:]) < 1e-6:
            break
    return invert_se3(T)
