"""Trajectory alignment: Umeyama (1991) least-squares Sim(3)/SE(3) fit of positions.

Trajectories are (N, 4, 4) float64 `world_from_cam` pose arrays. The estimate and the
ground truth are assumed to be associated frame by frame (row i of both is the same instant).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from vslam.geometry.se3 import check_poses, make_se3
from vslam.types import FloatArray

AlignMode = Literal["se3", "sim3", "none"]

ALIGN_MODES: tuple[str, ...] = ("se3", "sim3", "none")
MIN_POSES = 3
#: Rotation tolerance (on R^T R - I) of the evaluated trajectories: loose enough for poses
#: written with 6 decimals.
TRAJECTORY_ATOL = 1e-4


def check_trajectory_pair(
    est: np.ndarray, gt: np.ndarray, min_poses: int = MIN_POSES
) -> tuple[FloatArray, FloatArray]:
    """Validate an associated (estimate, ground truth) pair of (N, 4, 4) trajectories.

    Raises ValueError when either is malformed, their lengths differ, or N < `min_poses`.
    """
    est_arr = check_poses(est, "estimate", atol=TRAJECTORY_ATOL)
    gt_arr = check_poses(gt, "ground truth", atol=TRAJECTORY_ATOL)
    if len(est_arr) != len(gt_arr):
        raise ValueError(
            f"estimate and ground truth must be associated frame by frame: got {len(est_arr)} "
            f"estimated poses and {len(gt_arr)} ground-truth poses"
        )
    if len(est_arr) < min_poses:
        raise ValueError(f"need at least {min_poses} poses to evaluate, got {len(est_arr)}")
    return est_arr, gt_arr


def _check_points(p: np.ndarray, name: str) -> FloatArray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of points, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has non-finite entries")
    return arr


def _is_degenerate(centred: FloatArray, points: FloatArray) -> bool:
    """True when all points coincide (spread negligible relative to their magnitude)."""
    spread = float(np.sqrt((centred**2).sum(axis=1).mean()))
    return spread <= 1e-12 * max(1.0, float(np.abs(points).max()))


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool
) -> tuple[FloatArray, FloatArray, float]:
    """Least-squares similarity (or rigid) transform between corresponding point sets.

    Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", TPAMI 1991. Minimises sum_i ||dst_i - (s R src_i + t)||^2.

    Args:
        src: (N, 3) source points (e.g. estimated positions, metres).
        dst: (N, 3) destination points (e.g. ground-truth positions, metres).
        with_scale: estimate the scale `s`; otherwise s = 1 (rigid SE(3) fit).

    Returns:
        (R (3, 3) proper rotation, t (3,) metres, s float) with dst ≈ s R src + t. When the
        best orthogonal fit is a reflection, the sign correction of the last singular vector
        yields the best proper rotation instead.

    Raises:
        ValueError: mismatched shapes, N < 3, non-finite input, or degenerate input (all
            points of `src` or of `dst` identical).
    """
    src_arr = _check_points(src, "src")
    dst_arr = _check_points(dst, "dst")
    if src_arr.shape != dst_arr.shape:
        raise ValueError(
            f"src and dst must have the same shape, got {src_arr.shape} and {dst_arr.shape}"
        )
    n = len(src_arr)
    if n < MIN_POSES:
        raise ValueError(f"need at least {MIN_POSES} point pairs for alignment, got {n}")

    mu_src = src_arr.mean(axis=0)
    mu_dst = dst_arr.mean(axis=0)
    x = src_arr - mu_src
    y = dst_arr - mu_dst
    if _is_degenerate(x, src_arr):
        raise ValueError("degenerate alignment: all src positions are identical")
    if _is_degenerate(y, dst_arr):
        raise ValueError("degenerate alignment: all dst positions are identical")

    var_src = float((x**2).sum(axis=1).mean())
    cov = y.T @ x / n  # (3, 3) cross-covariance Sigma_xy of the paper
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = float((D * S).sum() / var_src) if with_scale else 1.0
    t = mu_dst - s * R @ mu_src
    return R, t, s


def align_trajectory(
    est: np.ndarray, gt: np.ndarray, mode: AlignMode = "se3"
) -> tuple[FloatArray, FloatArray, float]:
    """Align an estimated trajectory to the ground truth by its positions.

    Args:
        est: (N, 4, 4) estimated world_from_cam poses.
        gt: (N, 4, 4) ground-truth world_from_cam poses, associated frame by frame.
        mode: "se3" (rigid Umeyama), "sim3" (Umeyama with scale) or "none" (identity).

    Returns:
        aligned_est: (N, 4, 4) poses in the ground-truth world frame: rotation R @ R_i, translation
            s R t_i + t (valid rigid poses, only translations are scaled).
        gt_from_est: (4, 4) similarity [[s R, t], [0, 1]] with p_gt ≈ gt_from_est @ p_est
            (a rigid transform for "se3" / "none").
        scale: s (1.0 for "se3" and "none").

    Raises:
        ValueError: unknown mode, mismatched / too short trajectories, degenerate positions.
    """
    if mode not in ALIGN_MODES:
        raise ValueError(f"alignment mode must be one of {ALIGN_MODES}, got {mode!r}")
    est_arr, gt_arr = check_trajectory_pair(est, gt)
    if mode == "none":
        return est_arr.copy(), np.eye(4), 1.0
    R, t, s = umeyama(est_arr[:, :3, 3], gt_arr[:, :3, 3], with_scale=(mode == "sim3"))
    aligned = est_arr.copy()
    aligned[:, :3, :3] = R @ est_arr[:, :3, :3]
    aligned[:, :3, 3] = s * est_arr[:, :3, 3] @ R.T + t
    gt_from_est = make_se3(R, t)
    gt_from_est[:3, :3] *= s
    return aligned, gt_from_est, s
