"""Synthetic scenes with exact ground truth: landmark-level scenes and rendered image sequences."""

from vslam.synthetic.scenes import (
    FrameObservations,
    Scene,
    circle_scene,
    default_camera,
    kitti_like_camera,
    load_kitti_poses,
    perturb_poses,
    trajectory_scene,
)

__all__ = [
    "FrameObservations",
    "Scene",
    "circle_scene",
    "default_camera",
    "kitti_like_camera",
    "load_kitti_poses",
    "perturb_poses",
    "trajectory_scene",
]
