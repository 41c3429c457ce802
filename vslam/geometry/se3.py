"""SE(3) helpers on (4, 4) homogeneous matrices. Names carry frames: `a_from_b @ p_b = p_a`."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from vslam.types import FloatArray


def check_poses(poses: np.ndarray, name: str = "poses", atol: float = 1e-6) -> FloatArray:
    """Return `poses` as a float64 (N, 4, 4) array after checking it holds finite rigid poses.

    The one pose validator of vslam (`check_se3` is its single-pose form). A pose is rigid when
    its entries are finite, its rotation is proper and orthonormal (R^T R = I within `atol`, as
    `np.isclose`; loosen it for poses read from files written with few digits; det R > 0) and
    its last row is [0, 0, 0, 1].

    Raises:
        ValueError: a wrong shape, or what is wrong and the first offending pose indices.
    """
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be an (N, 4, 4) array of poses, got shape {T.shape}")
    _check_rigid(T, name, atol, indexed=True)
    return T


def check_se3(T: np.ndarray, name: str = "pose", atol: float = 1e-6) -> FloatArray:
    """Return `T` as float64 (4, 4) after checking it is a finite rigid pose (`check_poses`)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) matrix, got shape {T.shape}")
    _check_rigid(T[None], name, atol, indexed=False)
    return T


def _check_rigid(T: FloatArray, name: str, atol: float, indexed: bool) -> None:
    """Raise ValueError(`name` ...) unless every (4, 4) pose of (N, 4, 4) `T` is rigid; with
    `indexed`, the message names the first offending pose indices."""

    def where(bad: NDArray[np.intp]) -> str:
        return f" at pose indices {bad[:10].tolist()}" if indexed else ""

    bad = np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))
    if bad.size:
        raise ValueError(f"{name} has non-finite entries{where(bad)}")
    R = T[:, :3, :3]
    ortho = np.isclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=atol).all(axis=(1, 2))
    bad = np.flatnonzero(~ortho | (np.linalg.det(R) < 0))
    if bad.size:
        raise ValueError(f"{name} rotation is not orthonormal{where(bad)}")
    bad = np.flatnonzero(~np.isclose(T[:, 3, :], [0.0, 0.0, 0.0, 1.0]).all(axis=1))
    if bad.size:
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]{where(bad)}")


def make_se3(R: np.ndarray, t: np.ndarray) -> FloatArray:
    """(4, 4) from rotation (3, 3) and translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_se3(a_from_b: np.ndarray) -> FloatArray:
    """b_from_a from a_from_b, (4, 4) or (N, 4, 4)."""
    T = np.asarray(a_from_b, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(a_from_b: np.ndarray, points_b: np.ndarray) -> FloatArray:
    """Apply a (4, 4) transform to (N, 3) points in frame b; returns (N, 3) in frame a."""
    T = np.asarray(a_from_b, dtype=np.float64)
    p = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def exp_se3(xi: np.ndarray) -> FloatArray:
    """(4, 4) from a twist (6,) = (rotation vector rad, translation m) via first-order retraction.

    Rotation by the exponential map, translation added directly (GTSAM's default Pose3 retract
    differs only in the translation Jacobian; this is for perturbations and tests).
    """
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    return make_se3(Rotation.from_rotvec(xi[:3]).as_matrix(), xi[3:])


def rotation_angle(R: np.ndarray) -> float:
    """Rotation angle (rad) of a (3, 3) rotation matrix."""
    c = (np.trace(np.asarray(R)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_error(a_from_b_est: np.ndarray, a_from_b_ref: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error rad) between two poses of the same frame."""
    d = invert_se3(a_from_b_ref) @ np.asarray(a_from_b_est)
    return float(np.linalg.norm(a_from_b_est[:3, 3] - a_from_b_ref[:3, 3])), rotation_angle(
        d[:3, :3]
    )


def quat_xyzw_from_matrix(R: np.ndarray) -> FloatArray:
    """(4,) unit quaternion (qx, qy, qz, qw) with qw >= 0 from a (3, 3) rotation."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return q if q[3] >= 0 else -q


def matrix_from_quat_xyzw(q: np.ndarray) -> FloatArray:
    """(3, 3) rotation from (qx, qy, qz, qw); normalises the quaternion."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q} has zero or non-finite norm")
    return Rotation.from_quat(q / n).as_matrix()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> FloatArray:
    """world_from_cam (4, 4) for an OpenCV camera at `eye` looking at `target`.

    `up` is the world direction that should appear up in the image (image -y).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_se3(np.stack([x, y, z], axis=1), eye)
