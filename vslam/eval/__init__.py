"""Trajectory evaluation: Umeyama alignment, ATE, RPE, KITTI segment drift, endpoint drift, and
the shape agreement with an SfM reconstruction (for clips without ground truth)."""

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
from vslam.eval.sfm_agreement import (
    SfmAgreement,
    read_sfm_centres,
    sfm_agreement,
    trajectory_agreement,
)

__all__ = [
    "ALIGN_MODES",
    "KITTI_LENGTHS",
    "AteResult",
    "EndpointDriftResult",
    "KittiDriftResult",
    "KittiLengthStats",
    "RpeResult",
    "SfmAgreement",
    "align_trajectory",
    "ate",
    "check_trajectory_pair",
    "endpoint_drift",
    "evaluate",
    "kitti_drift",
    "path_length",
    "read_sfm_centres",
    "rpe",
    "sfm_agreement",
    "trajectory_agreement",
    "umeyama",
]
