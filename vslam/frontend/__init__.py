"""Stereo visual-odometry front end: grid-binned FAST, KLT stereo/temporal tracking, P3P RANSAC.

Public API::

    tracker = StereoTracker(camera, FrontendConfig.kitti())
    result = tracker.process(frame)          # FrameResult
    tracker.update_map(poses, landmarks)     # back-end corrections
"""

from vslam.frontend.config import PRESETS, FrontendConfig
from vslam.frontend.features import Features, detect_features
from vslam.frontend.keyframes import KeyframeDecision, KeyframePolicy
from vslam.frontend.pose import PoseEstimate, estimate_pose, pnp_ransac
from vslam.frontend.result import FrameResult, Status
from vslam.frontend.stereo import StereoMatches, match_stereo
from vslam.frontend.tracker import StereoTracker
from vslam.frontend.tracking import predict_pixels, track_features
from vslam.geometry.resection import refine_pose

__all__ = [
    "PRESETS",
    "Features",
    "FrameResult",
    "FrontendConfig",
    "KeyframeDecision",
    "KeyframePolicy",
    "PoseEstimate",
    "Status",
    "StereoMatches",
    "StereoTracker",
    "detect_features",
    "estimate_pose",
    "match_stereo",
    "pnp_ransac",
    "predict_pixels",
    "refine_pose",
    "track_features",
]
