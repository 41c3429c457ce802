"""Keep the ego pose on the static world when a mover holds many of the tracked points.

A P3P RANSAC returns the motion most points agree with. When an independently moving object
covers a large part of the image that can be the object's motion, not the camera's. After the
RANSAC, a second one on its outliers looks for another consistent motion; if there is one, the
two hypotheses are weighed the way a motion-model tracker (ORB-SLAM's "track with motion model")
would: the camera's motion is the one the constant-velocity prior predicted. The majority is
kept unless it is far from the prior (beyond plausible acceleration) and the other one is much
nearer to it; ties go to the hypothesis whose points are older landmarks (the established map).
"""

from __future__ import annotations

import logging

import numpy as np

from vslam.frontend.config import FrontendConfig
from vslam.frontend.pose import PoseEstimate, estimate_pose
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import invert_se3, rotation_angle
from vslam.types import FloatArray

logger = logging.getLogger(__name__)

__all__ = ["guard_ego", "prior_deviation"]


def prior_deviation(
    world_from_cam: FloatArray,
    predicted: FloatArray,
    step: float,
    config: FrontendConfig,
) -> float:
    """How surprising a pose is given the motion prior: 1 at the tolerance, larger beyond.

    Args:
        world_from_cam, predicted: (4, 4) poses.
        step: metres the prior moved the camera since the last frame.
        config: ``movers.ego_translation_tol``, ``ego_relative_tol``, ``ego_rotation_tol_deg``.
    """
    m = config.movers
    d = invert_se3(predicted) @ world_from_cam
    trans = float(np.linalg.norm(d[:3, 3])) / (m.ego_translation_tol + m.ego_relative_tol * step)
    rot = np.degrees(rotation_angle(d[:3, :3])) / m.ego_rotation_tol_deg
    return max(trans, float(rot))


def guard_ego(
    est: PoseEstimate,
    points_world: FloatArray,
    measurements: FloatArray,
    camera: StereoCamera,
    config: FrontendConfig,
    predicted: FloatArray,
    last: FloatArray | None,
    ages: FloatArray,
) -> PoseEstimate:
    """The ego-motion estimate, switched to the outliers' motion when that is the camera's.

    Args:
        est: the RANSAC estimate over all points.
        points_world: (N, 3) landmark positions, metres; measurements: (N, 3) (uL, uR, v) px.
        camera: the rig. config: front-end parameters (``movers.ego_*``).
        predicted: (4, 4) constant-velocity prediction of this frame's pose.
        last: (4, 4) pose of the previous frame (None: no prior motion known, no check).
        ages: (N,) frames since each landmark was made.
    Returns:
        `est`, or the estimate of the other motion with its inliers over all N points.
    """
    m = config.movers
    if not (m.enabled and m.ego_guard) or not est.success or last is None:
        return est
    out = np.flatnonzero(~est.inliers)
    if out.size < max(config.min_inliers, m.ego_min_fraction * est.num_inliers):
        return est
    step = float(np.linalg.norm((invert_se3(last) @ predicted)[:3, 3]))
    dev_main = prior_deviation(est.world_from_cam, predicted, step, config)
    if dev_main <= 1.0:
        return est
    alt = estimate_pose(points_world[out], measurements[out], camera, config)
    if not alt.success:
        return est
    dev_alt = prior_deviation(alt.world_from_cam, predicted, step, config)
    age_main = float(np.median(ages[est.inliers]))
    age_alt = float(np.median(ages[out[alt.inliers]]))
    if dev_alt > 0.5 * dev_main and not (dev_alt <= dev_main and age_alt > age_main):
        return est
    inliers = np.zeros(len(points_world), bool)
    inliers[out[alt.inliers]] = True
    logger.info(
        "ego motion: %d inliers far from the motion prior (%.1f), %d nearer (%.1f) kept",
        est.num_inliers,
        dev_main,
        alt.num_inliers,
        dev_alt,
    )
    return PoseEstimate(alt.world_from_cam, inliers, alt.num_inliers, True)
