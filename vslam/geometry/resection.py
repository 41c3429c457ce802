"""Pose-only refinement against known 3D points: stereo (uL, uR, v) and monocular (u, v)
reprojection residuals, and a small robust Gauss-Newton over the camera pose.

Used by the front end after P3P RANSAC and by the back end to refine a keyframe's pose guess
before it enters iSAM2.
"""

from __future__ import annotations

import cv2
import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3
from vslam.types import FloatArray

__all__ = ["measurement_errors", "refine_pose", "stereo_residuals"]

_UNIT_Z = np.array([0.0, 0.0, 1.0])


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
    mono = ~np.isfinite(meas[:, 1])
    # J is filled as (6, 3, N) (contiguous rows) and used as the (6, 3N) J^T of (uL, uR, v).
    jt = np.empty((6, 3, pts.shape[0]))
    jt[4, :2] = 0.0
    jt[3, 2] = 0.0
    for _ in range(max(0, iterations)):
        res, pc = stereo_residuals(T, pts, meas, stereo)
        front = np.isfinite(res).all(axis=1)
        if front.sum() < 3:
            break
        # Rows behind the camera (or unmeasured) weigh nothing: zero residual and weight.
        r = np.where(front[:, None], res, 0.0)
        pc = np.where(front[:, None], pc, _UNIT_Z)
        x, y = pc[:, 0], pc[:, 1]
        iz = 1.0 / pc[:, 2]
        xz, yz = x * iz, y * iz
        xrz = xz - stereo.baseline * iz
        # Analytic Jacobian of (uL, uR, v) w.r.t. the left perturbation xi = (omega, nu).
        fx_yz = fx * yz
        jt[0, 0] = -fx * xz * yz
        jt[1, 0] = fx * (1.0 + xz * xz)
        jt[2, 0] = -fx_yz
        jt[3, 0] = fx * iz
        jt[5, 0] = -fx * xz * iz
        jt[0, 1] = -fx * xrz * yz
        jt[1, 1] = fx * (1.0 + xrz * xz)
        jt[2, 1] = -fx_yz
        jt[3, 1] = jt[3, 0]
        jt[5, 1] = -fx * xrz * iz
        jt[0, 2] = -fy * (1.0 + yz * yz)
        jt[1, 2] = fy * xz * yz
        jt[2, 2] = fy * xz
        jt[4, 2] = fy * iz
        jt[5, 2] = -fy * yz * iz
        a = np.abs(r.T)  # (3, N)
        w = np.where(a <= huber_delta, 1.0, huber_delta / np.maximum(a, 1e-12))
        w[1, mono] = 0.0
        w[:, ~front] = 0.0
        jf = jt.reshape(6, -1)
        jw = jf * w.reshape(-1)
        H = jw @ jf.T
        g = jw @ r.T.reshape(-1)
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(delta).all():
            break
        dT = np.eye(4)
        dT[:3, :3] = cv2.Rodrigues(delta[:3])[0]
        dT[:3, 3] = delta[3:]
        T = dT @ T
        if np.linalg.norm(delta[:3]) < 1e-7 and np.linalg.norm(delta[3:]) < 1e-6:
            break
    return invert_se3(T)
