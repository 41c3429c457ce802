"""The one place that converts between vslam's numpy types and GTSAM's.

GTSAM pose variables are `world_from_cam` (GTSAM's Pose3 maps camera to world).
"""

from __future__ import annotations

import gtsam
import numpy as np

from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.types import FloatArray


def pose3_from_matrix(world_from_cam: np.ndarray) -> gtsam.Pose3:
    """gtsam.Pose3 from a (4, 4) matrix (re-orthonormalised to absorb float round-off)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*T[:3, 3]))


def matrix_from_pose3(pose: gtsam.Pose3) -> FloatArray:
    """(4, 4) float64 from a gtsam.Pose3."""
    return np.asarray(pose.matrix(), dtype=np.float64)


def cal3_s2(camera: PinholeCamera) -> gtsam.Cal3_S2:
    """gtsam.Cal3_S2 (no skew) from a pinhole camera; distortion is not represented."""
    return gtsam.Cal3_S2(camera.fx, camera.fy, 0.0, camera.cx, camera.cy)


def cal3_s2_stereo(stereo: StereoCamera) -> gtsam.Cal3_S2Stereo:
    """gtsam.Cal3_S2Stereo from a rectified stereo camera."""
    c = stereo.left
    return gtsam.Cal3_S2Stereo(c.fx, c.fy, 0.0, c.cx, c.cy, stereo.baseline)


def stereo_point2(measurement: np.ndarray) -> gtsam.StereoPoint2:
    """gtsam.StereoPoint2 from a (3,) (uL, uR, v) measurement."""
    uL, uR, v = (float(x) for x in np.asarray(measurement, dtype=np.float64).reshape(3))
    return gtsam.StereoPoint2(uL, uR, v)
