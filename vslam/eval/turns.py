"""Per-frame translation error, split into straights and turns.

Metric scale that holds on a straight road can still fail in a turn, and a trajectory-wide ATE
hides which. For every consecutive frame pair (i, i+1) this compares the estimated relative
motion cam_i_from_cam_i+1 with the true one: the translation error relative to the true step
length, ||t_est - t_gt|| / ||t_gt||, and the signed step-length ratio |t_est| / |t_gt| - 1 (> 0:
the step is over-estimated). Relative motions need no alignment and no scale is fitted, so a
metric scale error shows up in full.

A pair is a "turn" when the true yaw rate (the relative rotation about the camera's y axis, which
points down in a car) is at least `turn_deg_s`, a "straight" when it is at most `straight_deg_s`,
and neither in between; pairs whose true step is shorter than `min_step_m` (the car stands still)
are neither. The default thresholds come from KITTI 00 at 10 Hz: its 90-degree turns peak at
35-39 deg/s, 10 deg/s is about a quarter of that (the 21 % of its frame pairs with the highest
yaw rates), and 3 deg/s bounds the yaw rate of 65 % of its pairs, its straights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from vslam.eval.align import check_trajectory_pair
from vslam.types import FloatArray

__all__ = [
    "MIN_STEP_M",
    "STRAIGHT_DEG_S",
    "TURN_DEG_S",
    "FrameMotionErrors",
    "TurnSplit",
    "frame_motion_errors",
    "split_by_turns",
]

TURN_DEG_S = 10.0  # yaw rate at and above which a frame pair is in a turn, degrees per second
STRAIGHT_DEG_S = 3.0  # yaw rate at and below which a frame pair is on a straight
MIN_STEP_M = 0.05  # true steps shorter than this (a standing car) are left out, metres


@dataclass(frozen=True)
class FrameMotionErrors:
    """Errors of the N-1 consecutive frame pairs of a trajectory.

    Attributes:
        translation_error: (N-1,) ||t_est - t_gt|| / ||t_gt|| of the relative translations
            (fraction; NaN where the true step is shorter than `min_step_m`).
        step_ratio: (N-1,) |t_est| / |t_gt| - 1, signed (NaN as above).
        yaw_rate_deg_s: (N-1,) true yaw rate, degrees per second (signed, about camera y).
        step_m: (N-1,) true step length, metres.
        turn, straight: (N-1,) bool masks of the turn and straight pairs.
    """

    translation_error: FloatArray
    step_ratio: FloatArray
    yaw_rate_deg_s: FloatArray
    step_m: FloatArray
    turn: NDArray[np.bool_]
    straight: NDArray[np.bool_]


@dataclass(frozen=True)
class TurnSplit:
    """Medians of `FrameMotionErrors` over the straight and the turn pairs (NaN when none)."""

    straight_error: float
    turn_error: float
    straight_step_ratio: float
    turn_step_ratio: float
    all_error: float
    num_straight: int
    num_turn: int
    num_pairs: int


def frame_motion_errors(
    est: np.ndarray,
    gt: np.ndarray,
    timestamps: np.ndarray,
    turn_deg_s: float = TURN_DEG_S,
    straight_deg_s: float = STRAIGHT_DEG_S,
    min_step_m: float = MIN_STEP_M,
) -> FrameMotionErrors:
    """Per-pair translation errors and the straight/turn classes of a trajectory.

    Args:
        est: (N, 4, 4) estimated world_from_cam poses.
        gt: (N, 4, 4) true world_from_cam poses, frame by frame.
        timestamps: (N,) seconds, strictly increasing (for the yaw rate).
        turn_deg_s, straight_deg_s: class thresholds, 0 <= straight_deg_s <= turn_deg_s.
        min_step_m: shortest true step evaluated, metres (> 0).

    Raises:
        ValueError: mismatched or malformed poses or timestamps, N < 2, bad thresholds.
    """
    est_arr, gt_arr = check_trajectory_pair(est, gt)
    n = est_arr.shape[0]
    times = np.asarray(timestamps, dtype=np.float64)
    if n < 2:
        raise ValueError(f"need at least 2 poses, got {n}")
    if times.shape != (n,) or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise ValueError(f"timestamps must be ({n},) finite and strictly increasing seconds")
    if not 0 <= straight_deg_s <= turn_deg_s or not math.isfinite(turn_deg_s):
        raise ValueError(
            f"need 0 <= straight_deg_s <= turn_deg_s, got {straight_deg_s}, {turn_deg_s}"
        )
    if not min_step_m > 0:
        raise ValueError(f"min_step_m must be positive, got {min_step_m}")
    rel_est = np.linalg.inv(est_arr[:-1]) @ est_arr[1:]
    rel_gt = np.linalg.inv(gt_arr[:-1]) @ gt_arr[1:]
    t_est, t_gt = rel_est[:, :3, 3], rel_gt[:, :3, 3]
    step = np.linalg.norm(t_gt, axis=1)
    moving = step >= min_step_m
    safe = np.where(moving, step, 1.0)
    error = np.where(moving, np.linalg.norm(t_est - t_gt, axis=1) / safe, np.nan)
    ratio = np.where(moving, np.linalg.norm(t_est, axis=1) / safe - 1.0, np.nan)
    yaw = np.degrees(Rotation.from_matrix(rel_gt[:, :3, :3]).as_rotvec()[:, 1]) / np.diff(times)
    turn = moving & (np.abs(yaw) >= turn_deg_s)
    straight = moving & (np.abs(yaw) <= straight_deg_s) & ~turn
    return FrameMotionErrors(error, ratio, yaw, step, turn, straight)


def _median(x: FloatArray) -> float:
    return float(np.median(x)) if x.size else math.nan


def split_by_turns(errors: FrameMotionErrors) -> TurnSplit:
    """Median translation error and step ratio on the straights and in the turns."""
    moving = np.isfinite(errors.translation_error)
    return TurnSplit(
        straight_error=_median(errors.translation_error[errors.straight]),
        turn_error=_median(errors.translation_error[errors.turn]),
        straight_step_ratio=_median(errors.step_ratio[errors.straight]),
        turn_step_ratio=_median(errors.step_ratio[errors.turn]),
        all_error=_median(errors.translation_error[moving]),
        num_straight=int(errors.straight.sum()),
        num_turn=int(errors.turn.sum()),
        num_pairs=int(errors.turn.shape[0]),
    )
