"""Tests for the per-frame translation error on straights and in turns (vslam.eval.turns)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vslam.eval.turns import (
    STRAIGHT_DEG_S,
    TURN_DEG_S,
    frame_motion_errors,
    split_by_turns,
)
from vslam.geometry.se3 import make_se3


def _yaw(deg: float) -> np.ndarray:
    """Rotation about the camera's y axis (down in a car): a turn on a level road."""
    a = math.radians(deg)
    return np.array(
        [[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]]
    )


def _drive(steps: list[tuple[float, float]], scale_in_turns: float = 1.0) -> tuple:
    """(gt, est) (N, 4, 4): per frame a forward step (m) along camera z and a yaw (deg); est
    has the same rotations and its steps scaled by `scale_in_turns` where the yaw is non-zero."""
    gt = [np.eye(4)]
    est = [np.eye(4)]
    for step, yaw in steps:
        rel = make_se3(_yaw(yaw), np.array([0.0, 0.0, step]))
        gt.append(gt[-1] @ rel)
        s = scale_in_turns if yaw else 1.0
        est.append(est[-1] @ make_se3(_yaw(yaw), np.array([0.0, 0.0, step * s])))
    return np.array(gt), np.array(est)


def test_straights_and_turns_are_told_apart() -> None:
    # 10 Hz: 20 straight steps, a 90-degree turn of 30 steps (30 deg/s), 10 gentle curve steps
    # (0.5 deg a frame, 5 deg/s: neither class), a standstill of 5 frames, 15 straight steps
    steps = [(1.0, 0.0)] * 20 + [(0.5, 3.0)] * 30 + [(1.0, 0.5)] * 10
    steps += [(0.0, 0.0)] * 5 + [(1.0, 0.0)] * 15
    gt, est = _drive(steps, scale_in_turns=1.1)
    times = np.arange(len(gt)) * 0.1
    errors = frame_motion_errors(est, gt, times)
    assert errors.translation_error.shape == (len(steps),)
    assert errors.turn.sum() == 30 and errors.straight.sum() == 35
    assert not (errors.turn & errors.straight).any()
    assert np.allclose(np.abs(errors.yaw_rate_deg_s[20:50]), 30.0)
    assert np.isnan(errors.translation_error[60:65]).all()  # standing still
    split = split_by_turns(errors)
    assert split.num_turn == 30 and split.num_straight == 35 and split.num_pairs == len(steps)
    assert split.turn_error == pytest.approx(0.1) and split.turn_step_ratio == pytest.approx(0.1)
    assert split.straight_error == pytest.approx(0.0, abs=1e-9)
    assert split.straight_step_ratio == pytest.approx(0.0, abs=1e-9)


def test_errors_need_no_alignment_and_see_the_direction() -> None:
    gt, _ = _drive([(1.0, 0.0)] * 10 + [(1.0, 2.0)] * 10)
    times = np.arange(len(gt)) * 0.1
    # a rigid change of the world frame changes nothing
    moved = make_se3(_yaw(40.0), np.array([5.0, -2.0, 3.0])) @ gt
    assert np.nanmax(frame_motion_errors(moved, gt, times).translation_error) < 1e-9
    # a step of the right length in the wrong direction is an error, not a length error
    est = gt.copy()
    rel = np.linalg.inv(gt[4]) @ gt[5]
    sideways = make_se3(rel[:3, :3], np.array([0.0, 0.0, 0.0]))
    sideways[:3, 3] = _yaw(90.0) @ rel[:3, 3]
    est[5:] = est[4] @ sideways @ np.linalg.inv(gt[5]) @ gt[5:]
    e = frame_motion_errors(est, gt, times)
    assert e.translation_error[4] == pytest.approx(math.sqrt(2.0))
    assert e.step_ratio[4] == pytest.approx(0.0, abs=1e-9)
    assert np.nanmax(np.delete(e.translation_error, 4)) < 1e-9


def test_thresholds_and_empty_classes() -> None:
    gt, est = _drive([(1.0, 0.0)] * 8)
    times = np.arange(len(gt)) * 0.1
    split = split_by_turns(frame_motion_errors(est, gt, times))
    assert split.num_turn == 0 and math.isnan(split.turn_error)
    assert split.num_straight == 8 and split.straight_error == pytest.approx(0.0, abs=1e-12)
    assert 0 < STRAIGHT_DEG_S < TURN_DEG_S
    # at 1 Hz 2.5-degree frames are 2.5 deg/s, a straight by the default thresholds; at 20 Hz a turn
    gt, est = _drive([(1.0, 2.5)] * 8)
    slow = frame_motion_errors(est, gt, np.arange(len(gt), dtype=float))
    assert slow.straight.all() and not slow.turn.any()
    fast = frame_motion_errors(est, gt, np.arange(len(gt)) * 0.05)
    assert fast.turn.all()


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"timestamps": np.zeros(9)}, "strictly increasing"),
        ({"timestamps": np.arange(8.0)}, "timestamps"),
        ({"turn_deg_s": 2.0, "straight_deg_s": 3.0}, "straight_deg_s"),
        ({"min_step_m": 0.0}, "min_step_m"),
    ],
)
def test_bad_arguments(kwargs: dict, fragment: str) -> None:
    gt, est = _drive([(1.0, 0.0)] * 8)
    args = {"timestamps": np.arange(9) * 0.1} | kwargs
    with pytest.raises(ValueError, match=fragment):
        frame_motion_errors(est, gt, **args)
    with pytest.raises(ValueError):
        frame_motion_errors(est[:1], gt[:1], np.zeros(1))
