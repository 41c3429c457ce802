"""Trajectory evaluation: Umeyama alignment, ATE, RPE, KITTI segment drift, endpoint drift."""

from vslam.eval.align import (
    ALIGN_MODES,
    align_trajectory,
    check_trajectory_pair,
    umeyama,
)
from vslam.eval.metrics import (
    KITTI_LENGTHS,
    AteResult,
    EndpointDriftResult,
    KittiDriftResult,
    KittiLengthStats,
    RpeResult,
    ate,
    endpoint_drift,
    evaluate,
    kitti_drift,
    path_length,
    rpe,
)

__all__ = [
    "ALIGN_MODES",
    "KITTI_LENGTHS",
    "AteResult",
    "EndpointDriftResult",
    "KittiDriftResult",
    "KittiLengthStats",
    "RpeResult",
    "align_trajectory",
    "ate",
    "check_trajectory_pair",
    "endpoint_drift",
    "evaluate",
    "kitti_drift",
    "path_length",
    "rpe",
    "umeyama",
]
