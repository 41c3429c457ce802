"""Camera models, SE(3) helpers and the GTSAM adapter."""

from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.resection import refine_pose, stereo_residuals
from vslam.geometry.se3 import (
    check_poses,
    check_se3,
    exp_se3,
    invert_se3,
    look_at,
    make_se3,
    matrix_from_quat_xyzw,
    pose_error,
    quat_xyzw_from_matrix,
    rotation_angle,
    transform_points,
)

__all__ = [
    "PinholeCamera",
    "StereoCamera",
    "check_poses",
    "check_se3",
    "exp_se3",
    "invert_se3",
    "look_at",
    "make_se3",
    "matrix_from_quat_xyzw",
    "pose_error",
    "quat_xyzw_from_matrix",
    "refine_pose",
    "rotation_angle",
    "stereo_residuals",
    "transform_points",
]
