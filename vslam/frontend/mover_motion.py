"""Geometry of independently moving points: stereo point covariances, the motion gate, rigid
3D-3D motion fits (weighted Kabsch), a RANSAC for rigid motions and spatial clustering.

A point measured by stereo in two frames has two 3D positions; once both are in the world frame
(the ego motion removed) a static point stays put up to its triangulation noise, whose depth part
grows with Z^2. Every test here is a Mahalanobis distance against that noise, so near and far
points are judged alike.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from vslam.geometry.camera import StereoCamera
from vslam.types import FloatArray

#: Points a RANSAC hypothesis is scored on at most.
SCORE_POINTS = 200

__all__ = [
    "apply_motion",
    "cluster_points",
    "fit_rigid",
    "mahalanobis2",
    "motion_ransac",
    "refine_rigid",
    "stereo_covariance",
]


def stereo_covariance(
    meas: FloatArray, camera: StereoCamera, pixel_sigma: float, disparity_sigma: float
) -> FloatArray:
    """(N, 3, 3) covariance of stereo-triangulated points in the left camera frame, m^2.

    First-order propagation through p = b / d * (uL - cx, (v - cy) fx / fy, fx), d = uL - uR,
    with ``pixel_sigma`` px on uL and v and ``disparity_sigma`` px on uR; the depth variance
    grows with Z^4 (sigma_Z with Z^2).

    Args:
        meas: (N, 3) (uL, uR, v) px.
        camera: the rectified rig.
        pixel_sigma, disparity_sigma: measurement noise, px.
    """
    m = np.asarray(meas, dtype=np.float64).reshape(-1, 3)
    cam = camera.left
    b = camera.baseline
    d = np.maximum(m[:, 0] - m[:, 1], 1e-3)
    a = np.stack([m[:, 0] - cam.cx, (m[:, 2] - cam.cy) * cam.fx / cam.fy, np.full(len(m), cam.fx)])
    a = a.T  # (N, 3)
    s = (b / d)[:, None]
    s2 = (b / d**2)[:, None]
    j_ul = s * np.array([1.0, 0.0, 0.0]) - s2 * a
    j_ur = s2 * a
    j_v = s * np.array([0.0, cam.fx / cam.fy, 0.0])
    cov = (
        pixel_sigma**2 * (j_ul[:, :, None] * j_ul[:, None, :] + j_v[:, :, None] * j_v[:, None, :])
        + disparity_sigma**2 * j_ur[:, :, None] * j_ur[:, None, :]
    )
    return cov


def rotate_covariance(rotation: FloatArray, cov: FloatArray) -> FloatArray:
    """(N, 3, 3) covariances expressed in another frame: R C R^T for a (3, 3) rotation R."""
    return np.einsum("ij,njk,lk->nil", rotation, cov, rotation)


def mahalanobis2(residual: FloatArray, cov_inv: FloatArray) -> FloatArray:
    """Squared Mahalanobis norm r^T C^-1 r of residuals (..., N, 3) with (N, 3, 3) inverses."""
    # The symmetric quadratic form spelled out: elementwise work, far faster than a batched
    # 3x3 product over (hypotheses x points).
    x, y, z = residual[..., 0], residual[..., 1], residual[..., 2]
    c = cov_inv
    return (
        c[:, 0, 0] * x * x
        + c[:, 1, 1] * y * y
        + c[:, 2, 2] * z * z
        + (c[:, 0, 1] + c[:, 1, 0]) * x * y
        + (c[:, 0, 2] + c[:, 2, 0]) * x * z
        + (c[:, 1, 2] + c[:, 2, 1]) * y * z
    )


def apply_motion(motion: FloatArray, points: FloatArray) -> FloatArray:
    """(N, 3) points moved by a (4, 4) rigid motion (or (K, N, 3) by a (K, 4, 4) stack)."""
    if motion.ndim == 3:
        return np.einsum("kij,nj->kni", motion[:, :3, :3], points) + motion[:, None, :3, 3]
    return points @ motion[:3, :3].T + motion[:3, 3]


def fit_rigid(src: FloatArray, dst: FloatArray, weights: FloatArray | None = None) -> FloatArray:
    """Weighted least-squares rigid motion (Kabsch / Umeyama without scale): dst ~ R src + t.

    Args:
        src, dst: (N, 3) or a stack (K, N, 3) of corresponding points, N >= 3.
        weights: (N,) or (K, N) non-negative weights (None: equal).
    Returns:
        (4, 4) motion, or (K, 4, 4) for stacked input.
    """
    single = src.ndim == 2
    P = src[None] if single else src
    Q = dst[None] if single else dst
    if weights is None:
        w = np.ones(P.shape[:2])
    else:
        w = np.broadcast_to(weights, P.shape[:2]).astype(np.float64)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    mp = np.einsum("kn,kni->ki", w, P)
    mq = np.einsum("kn,kni->ki", w, Q)
    H = np.einsum("kn,kni,knj->kij", w, P - mp[:, None], Q - mq[:, None])
    U, _, Vt = np.linalg.svd(H)
    sign = np.sign(np.linalg.det(np.einsum("kji,klj->kil", Vt, U)))
    sign[sign == 0] = 1.0
    D = np.zeros((len(P), 3, 3))
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = sign
    R = np.einsum("kji,kjl,kml->kim", Vt, D, U)
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = mq - np.einsum("kij,kj->ki", R, mp)
    return T[0] if single else T


def refine_rigid(
    motion: FloatArray, src: FloatArray, dst: FloatArray, cov_inv: FloatArray, iterations: int = 3
) -> FloatArray:
    """Gauss-Newton on sum r^T C^-1 r, r = dst - (R src + t): the rigid motion that respects each
    point's anisotropic noise (lateral errors are far smaller than depth errors).

    Args:
        motion: (4, 4) starting motion. src, dst: (N, 3). cov_inv: (N, 3, 3).
    Returns:
        (4, 4) refined motion (R <- exp(w) R, t <- t + dt).
    """
    T = motion.copy()
    for _ in range(iterations):
        p = src @ T[:3, :3].T
        r = dst - p - T[:3, 3]
        J = np.zeros((len(src), 3, 6))
        # d(R src)/dw = -[R src]x, so dr/dw = [p]x; dr/dt = -I.
        J[:, 0, 1], J[:, 0, 2] = -p[:, 2], p[:, 1]
        J[:, 1, 0], J[:, 1, 2] = p[:, 2], -p[:, 0]
        J[:, 2, 0], J[:, 2, 1] = -p[:, 1], p[:, 0]
        J[:, :, 3:] = -np.eye(3)
        JtW = np.swapaxes(J, 1, 2) @ cov_inv  # (N, 6, 3)
        H = (JtW @ J).sum(axis=0)
        g = (JtW @ r[:, :, None]).sum(axis=0)[:, 0]
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        w = delta[:3]
        angle = float(np.linalg.norm(w))
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        if angle > 1e-12:
            dR = np.eye(3) + np.sin(angle) / angle * K + (1 - np.cos(angle)) / angle**2 * K @ K
        else:
            dR = np.eye(3) + K
        T[:3, :3] = dR @ T[:3, :3]
        T[:3, 3] = T[:3, 3] + delta[3:]
        if np.linalg.norm(delta) < 1e-9:
            break
    return T


def _refine(
    motion: FloatArray,
    src: FloatArray,
    dst: FloatArray,
    cov_inv: FloatArray,
    gate: float,
    min_points: int,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Re-fit a motion on its inliers until they settle; the motion and the final inlier mask."""
    inl = mahalanobis2(dst - apply_motion(motion, src), cov_inv) < gate
    for _ in range(6):
        if inl.sum() < min_points:
            break
        motion = refine_rigid(motion, src[inl], dst[inl], cov_inv[inl])
        new = mahalanobis2(dst - apply_motion(motion, src), cov_inv) < gate
        if np.array_equal(new, inl):
            break
        inl = new
    return motion, inl


def motion_ransac(
    src: FloatArray,
    dst: FloatArray,
    cov_inv: FloatArray,
    weights: FloatArray,
    gate: float,
    min_points: int,
    sample_radius: float,
    iterations: int,
    rng: np.random.Generator,
    hypotheses: list[FloatArray] | None = None,
) -> tuple[FloatArray | None, NDArray[np.bool_]]:
    """The rigid motion that most points agree with, from spatially close 3-point samples.

    Each sample is a random point and two random others within ``sample_radius`` of it (a rigid
    object is compact, so its minimal samples are too); it gives two hypotheses, its Kabsch fit
    and its mean translation (robust when the depth noise swamps a small object's rotation).
    The one with the most points within ``gate`` (squared Mahalanobis distance of dst - M src)
    is re-fitted on its inliers.

    Args:
        src, dst: (N, 3) world positions of the points in the previous and current frame, m.
        cov_inv: (N, 3, 3) inverse covariances of dst - M src.
        weights: (N,) fit weights (e.g. inverse depth variance).
        gate: chi-square threshold (3 degrees of freedom).
        min_points: fewest inliers accepted.
        sample_radius: m, how far apart a sample's points may be.
        iterations: number of samples drawn.
        rng: seeded generator.
        hypotheses: extra (4, 4) motions to score too (e.g. the predicted motion of a track).
    Returns:
        ((4, 4) motion or None, (N,) inlier mask).
    """
    n = len(src)
    none = (None, np.zeros(n, bool))
    if n < max(3, min_points):
        return none
    cands: list[FloatArray] = list(hypotheses or [])
    seeds = rng.integers(0, n, size=iterations)
    # Two distinct random members of each seed's neighbourhood (which holds the seed itself);
    # a sample that drew the seed is dropped. The r-th member of a row is where the row's
    # running count passes r.
    near = ((dst[seeds][:, None] - dst[None]) ** 2).sum(axis=2) <= sample_radius**2
    counts = near.sum(axis=1)
    u = rng.random((iterations, 2))
    first = (u[:, 0] * counts).astype(np.int64)
    second = (u[:, 1] * (counts - 1)).astype(np.int64)
    second += second >= first
    running = np.cumsum(near, axis=1)
    a = (running <= first[:, None]).sum(axis=1)
    b = (running <= second[:, None]).sum(axis=1)
    use = (counts >= 3) & (a != seeds) & (b != seeds)
    idx = np.stack([seeds[use], a[use], b[use]], axis=1)
    p = src[idx]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    cross = e1[:, [1, 2, 0]] * e2[:, [2, 0, 1]] - e1[:, [2, 0, 1]] * e2[:, [1, 2, 0]]
    idx = idx[(cross**2).sum(axis=1) > 1e-8]  # (nearly) collinear samples leave a rotation free
    if len(idx):
        cands.extend(fit_rigid(src[idx], dst[idx], weights[idx]))
        w = weights[idx] / weights[idx].sum(axis=1, keepdims=True)
        shift = np.einsum("kn,kni->ki", w, dst[idx] - src[idx])
        trans = np.tile(np.eye(4), (len(idx), 1, 1))
        trans[:, :3, 3] = shift
        cands.extend(trans)
    if not cands:
        return none
    stack = np.asarray(cands)
    # Hypotheses are scored on at most SCORE_POINTS points (a large object has plenty).
    sub = np.arange(n) if n <= SCORE_POINTS else rng.choice(n, SCORE_POINTS, replace=False)
    m2 = mahalanobis2(dst[sub][None] - apply_motion(stack, src[sub]), cov_inv[sub])
    best = int(np.argmax((m2 < gate).sum(axis=1)))
    if (m2[best] < gate).sum() * n / len(sub) < min_points:
        return none
    motion, inl = _refine(stack[best], src, dst, cov_inv, gate, min_points)
    if inl.sum() < min_points:
        return none
    return motion, inl


def cluster_points(points: FloatArray, link: FloatArray | float) -> NDArray[np.int64]:
    """(N,) connected-component labels of points linked when closer than their link distance.

    Args:
        points: (N, 3) m.
        link: scalar or (N,) per-point link distance, m; a pair links when its distance is below
            the mean of its two points' links (noisier, farther points link farther).
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64)
    lk = np.broadcast_to(np.asarray(link, dtype=np.float64), (n,))
    pairs = cKDTree(points).query_pairs(r=float(lk.max()), output_type="ndarray")
    if len(pairs):
        d = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
        pairs = pairs[d < 0.5 * (lk[pairs[:, 0]] + lk[pairs[:, 1]])]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return labels.astype(np.int64)
