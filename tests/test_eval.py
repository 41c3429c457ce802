"""Tests for vslam.eval: Umeyama alignment, ATE, RPE, KITTI drift, endpoint drift, summary."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vslam.eval import (
    align_trajectory,
    ate,
    endpoint_drift,
    evaluate,
    kitti_drift,
    path_length,
    rpe,
    umeyama,
)
from vslam.geometry.se3 import exp_se3, invert_se3, make_se3, rotation_angle


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


def _random_trajectory(rng: np.random.Generator, n: int, step: float = 0.5) -> np.ndarray:
    """(n, 4, 4) smooth-ish random walk: positions and orientations both drift."""
    steps = rng.normal(scale=step, size=(n, 3))
    steps[0] = 0.0
    pos = np.cumsum(steps, axis=0)
    rotvecs = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    poses[:, :3, 3] = pos
    return poses


def _straight_trajectory(length_m: float, step_m: float, wobble: bool = True) -> np.ndarray:
    """(n, 4, 4) poses moving along +x with `step_m` spacing; orientation wobbles in yaw."""
    n = round(length_m / step_m) + 1
    x = np.arange(n) * step_m
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = x
    if wobble:
        yaw = 0.2 * np.sin(x / 37.0)
        poses[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    return poses


def _transform_world(W: np.ndarray, poses: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Apply the similarity p' = s R p + t of W = (R, t) to world_from_cam poses."""
    out = poses.copy()
    out[:, :3, :3] = W[:3, :3] @ poses[:, :3, :3]
    out[:, :3, 3] = scale * poses[:, :3, 3] @ W[:3, :3].T + W[:3, 3]
    return out


# ---------------------------------------------------------------- Umeyama / alignment


@pytest.mark.parametrize("with_scale", [True, False])
def test_umeyama_recovers_known_transform(with_scale: bool) -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(scale=5.0, size=(50, 3))
    R_true = _random_rotation(rng)
    t_true = rng.normal(scale=10.0, size=3)
    s_true = 2.7 if with_scale else 1.0
    dst = s_true * src @ R_true.T + t_true
    R, t, s = umeyama(src, dst, with_scale=with_scale)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    assert s == pytest.approx(s_true, abs=1e-9)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(
    quat=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda q: np.linalg.norm(q) > 0.1
    ),
    scale=st.floats(0.05, 20.0),
    trans=st.lists(st.floats(-100.0, 100.0), min_size=3, max_size=3),
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(3, 40),
)
def test_umeyama_property_sim3(
    quat: list[float], scale: float, trans: list[float], seed: int, n: int
) -> None:
    rng = np.random.default_rng(seed)
    src = rng.uniform(-10.0, 10.0, size=(n, 3))
    R_true = Rotation.from_quat(np.asarray(quat) / np.linalg.norm(quat)).as_matrix()
    t_true = np.asarray(trans)
    dst = scale * src @ R_true.T + t_true
    R, t, s = umeyama(src, dst, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(R, R_true, atol=1e-7)
    assert s == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(s * src @ R.T + t, dst, atol=1e-7)


def test_umeyama_reflection_returns_proper_rotation() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    dst = src @ mirror.T  # best orthogonal fit is a reflection
    for with_scale in (True, False):
        R, _, s = umeyama(src, dst, with_scale=with_scale)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        assert s > 0


def test_umeyama_input_errors() -> None:
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(10, 3))
    with pytest.raises(ValueError, match="same shape"):
        umeyama(pts, pts[:9], with_scale=True)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(pts[:2], pts[:2], with_scale=False)
    with pytest.raises(ValueError, match="identical"):
        umeyama(np.ones((10, 3)), pts, with_scale=True)
    with pytest.raises(ValueError, match="identical"):
        umeyama(pts, np.full((10, 3), 4.0), with_scale=True)
    with pytest.raises(ValueError, match="N, 3"):
        umeyama(pts[:, :2], pts[:, :2], with_scale=True)


def test_align_trajectory_sim3_recovers_poses() -> None:
    rng = np.random.default_rng(3)
    gt = _random_trajectory(rng, 100)
    W = make_se3(_random_rotation(rng), rng.normal(scale=20.0, size=3))
    est = _transform_world(W, gt, scale=0.4)
    aligned, gt_from_est, s = align_trajectory(est, gt, "sim3")
    assert s == pytest.approx(1.0 / 0.4, rel=1e-9)
    np.testing.assert_allclose(aligned, gt, atol=1e-9)
    p_est = np.c_[est[:, :3, 3], np.ones(len(est))]
    np.testing.assert_allclose((p_est @ gt_from_est.T)[:, :3], gt[:, :3, 3], atol=1e-9)

    aligned_none, T_none, s_none = align_trajectory(est, gt, "none")
    np.testing.assert_array_equal(aligned_none, est)
    np.testing.assert_array_equal(T_none, np.eye(4))
    assert s_none == 1.0
    with pytest.raises(ValueError, match="mode"):
        align_trajectory(est, gt, "sim2")  # type: ignore[arg-type]


# ---------------------------------------------------------------- ATE


def test_ate_rigid_transform_is_zero_with_se3() -> None:
    rng = np.random.default_rng(4)
    gt = _random_trajectory(rng, 200)
    W = make_se3(_random_rotation(rng), rng.normal(scale=50.0, size=3))
    est = _transform_world(W, gt)
    res = ate(est, gt, "se3")
    assert res.rmse < 1e-9 and res.max < 1e-9
    assert res.scale == 1.0
    assert res.errors.shape == (200,)
    np.testing.assert_allclose(res.alignment, invert_se3(W), atol=1e-9)
    assert ate(est, gt, "none").rmse > 1.0


def test_ate_scaled_is_zero_only_with_sim3() -> None:
    rng = np.random.default_rng(5)
    gt = _random_trajectory(rng, 200)
    W = make_se3(_random_rotation(rng), rng.normal(scale=5.0, size=3))
    est = _transform_world(W, gt, scale=2.5)
    assert ate(est, gt, "se3").rmse > 0.5
    res = ate(est, gt, "sim3")
    assert res.rmse < 1e-9
    assert res.scale == pytest.approx(1.0 / 2.5, rel=1e-9)


def test_ate_matches_additive_noise_rms() -> None:
    rng = np.random.default_rng(6)
    gt = _random_trajectory(rng, 4000, step=1.0)
    sigma = 0.02
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=sigma, size=(4000, 3))
    res = ate(est, gt, "se3")
    expected = sigma * math.sqrt(3.0)
    assert res.rmse == pytest.approx(expected, rel=0.05)
    assert res.mean < res.rmse <= res.max
    assert res.median <= res.max


def test_ate_input_errors() -> None:
    rng = np.random.default_rng(7)
    gt = _random_trajectory(rng, 20)
    with pytest.raises(ValueError, match="frame by frame"):
        ate(gt[:19], gt)
    with pytest.raises(ValueError, match="at least 3"):
        ate(gt[:2], gt[:2])
    still = np.tile(np.eye(4), (10, 1, 1))
    with pytest.raises(ValueError, match="identical"):
        ate(still, still, "se3")
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        ate(gt[:, :3, :], gt[:, :3, :])
    bad = gt.copy()
    bad[5, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        ate(bad, gt)


# ---------------------------------------------------------------- RPE


def _with_constant_step_error(gt: np.ndarray, D: np.ndarray) -> np.ndarray:
    """est_{i+1} = est_i (gt_i^-1 gt_{i+1}) D, so every 1-frame RPE equals D."""
    est = np.empty_like(gt)
    est[0] = gt[0]
    for i in range(len(gt) - 1):
        est[i + 1] = est[i] @ invert_se3(gt[i]) @ gt[i + 1] @ D
    return est


def test_rpe_constant_per_step_error() -> None:
    rng = np.random.default_rng(8)
    gt = _random_trajectory(rng, 300)
    D = exp_se3(np.r_[np.radians(0.5) * np.array([0.6, 0.0, 0.8]), 0.03, -0.04, 0.0])
    est = _with_constant_step_error(gt, D)
    # a rigid change of the estimate's world frame must not change the RPE
    est = _transform_world(make_se3(_random_rotation(rng), [3.0, -2.0, 1.0]), est)
    res = rpe(est, gt, delta=1)
    assert res.count == 299
    assert res.trans_rmse == pytest.approx(0.05, abs=1e-9)
    assert res.trans_mean == pytest.approx(0.05, abs=1e-9)
    assert res.rot_rmse == pytest.approx(0.5, abs=1e-7)
    assert res.rot_mean == pytest.approx(0.5, abs=1e-7)

    res3 = rpe(est, gt, delta=3)
    assert res3.count == 297
    assert res3.rot_mean > res.rot_mean


def test_rpe_metres_pairs_and_scale_error() -> None:
    gt = _straight_trajectory(50.0, 0.1)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    res = rpe(est, gt, delta=1.0, unit="metres")
    assert res.count == len(gt) - 10
    assert res.trans_rmse == pytest.approx(0.01, rel=1e-6)
    assert res.rot_rmse < 1e-5  # arccos-based angle: ~1e-6 deg round-off near identity
    too_long = rpe(est, gt, delta=60.0, unit="metres")
    assert too_long.count == 0 and math.isnan(too_long.trans_rmse)


def test_rpe_bad_arguments() -> None:
    gt = _straight_trajectory(5.0, 0.5)
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=0)
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=len(gt))
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=1.5)
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=-1.0, unit="metres")
    with pytest.raises(ValueError, match="unit"):
        rpe(gt, gt, unit="seconds")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="frame by frame"):
        rpe(gt, gt[:-1])


# ---------------------------------------------------------------- KITTI drift


def test_kitti_drift_constant_scale_drift_1km() -> None:
    gt = _straight_trajectory(1000.0, 0.1)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    res = kitti_drift(est, gt)
    assert not res.fallback
    assert res.lengths_used == (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
    assert res.trans_pct == pytest.approx(1.0, abs=0.005)
    assert res.rot_deg_per_m < 1e-7
    assert res.path_length_m == pytest.approx(1000.0, rel=1e-9)
    assert len(res.per_length) == 8
    assert res.num_segments == sum(p.num_segments for p in res.per_length)
    by_len = {p.length: p for p in res.per_length}
    assert 199 <= by_len[800.0].num_segments <= 201
    assert 899 <= by_len[100.0].num_segments <= 901
    for p in res.per_length:
        assert p.trans_pct == pytest.approx(1.0, abs=0.005)


def test_kitti_drift_constant_rotation_drift() -> None:
    gt = _straight_trajectory(1000.0, 0.1, wobble=False)
    # per 0.1 m step, 0.001 deg about the travel axis: commutes with the motion => 0.01 deg/m
    D = make_se3(Rotation.from_euler("x", 0.001, degrees=True).as_matrix(), np.zeros(3))
    est = _with_constant_step_error(gt, D)
    res = kitti_drift(est, gt, step=50)
    assert res.rot_deg_per_m == pytest.approx(0.01, rel=0.01)
    assert res.trans_pct < 1e-6


def test_kitti_drift_short_path_fallback() -> None:
    gt = _straight_trajectory(50.0, 0.1)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    res = kitti_drift(est, gt)
    assert res.fallback
    assert res.lengths_used == (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
    assert res.num_segments > 0
    assert res.trans_pct == pytest.approx(1.0, abs=0.03)


def test_kitti_drift_tiny_path_returns_nan() -> None:
    gt = _straight_trajectory(0.5, 0.05)
    res = kitti_drift(gt, gt)
    assert res.num_segments == 0
    assert res.fallback and res.lengths_used == ()
    assert math.isnan(res.trans_pct) and math.isnan(res.rot_deg_per_m)
    still = np.tile(np.eye(4), (5, 1, 1))
    assert kitti_drift(still, still).num_segments == 0


def test_kitti_drift_bad_arguments() -> None:
    gt = _straight_trajectory(10.0, 1.0)
    with pytest.raises(ValueError, match="lengths"):
        kitti_drift(gt, gt, lengths=())
    with pytest.raises(ValueError, match="step"):
        kitti_drift(gt, gt, step=0)
    with pytest.raises(ValueError, match="frame by frame"):
        kitti_drift(gt[1:], gt)


# ---------------------------------------------------------------- endpoint drift, path length


def test_endpoint_drift_known_offset() -> None:
    rng = np.random.default_rng(9)
    gt = _random_trajectory(rng, 100)
    W = make_se3(_random_rotation(rng), rng.normal(scale=10.0, size=3))
    est = _transform_world(W, gt)
    offset = np.array([0.3, -0.4, 1.2])  # |offset| = 1.3 m, in the GT world frame
    est[-1, :3, 3] += W[:3, :3] @ offset
    res = endpoint_drift(est, gt)
    L = path_length(gt)
    assert res.error_m == pytest.approx(1.3, abs=1e-9)
    assert res.error_pct == pytest.approx(1.3 / L * 100.0, rel=1e-9)
    assert res.rot_error_deg < 1e-5
    assert res.path_length_m == pytest.approx(L)

    scaled = _transform_world(W, gt, scale=3.0)
    assert endpoint_drift(scaled, gt, "se3").error_m > 1.0
    res_sim = endpoint_drift(scaled, gt, "sim3")
    assert res_sim.error_m < 1e-9
    assert res_sim.scale == pytest.approx(1.0 / 3.0, rel=1e-9)
    assert endpoint_drift(gt, gt, "none").error_m == 0.0
    with pytest.raises(ValueError, match="frame by frame"):
        endpoint_drift(est[:-1], gt)
    with pytest.raises(ValueError, match="mode"):
        endpoint_drift(est, gt, "affine")  # type: ignore[arg-type]


def test_path_length() -> None:
    gt = _straight_trajectory(12.5, 0.5)
    assert path_length(gt) == pytest.approx(12.5)
    assert path_length(gt[:1]) == 0.0


# ---------------------------------------------------------------- summary


def test_evaluate_is_json_ready() -> None:
    rng = np.random.default_rng(10)
    gt = _random_trajectory(rng, 150)
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=0.01, size=(150, 3))
    summary = evaluate(est, gt, "se3")
    text = json.dumps(summary, allow_nan=False)
    assert json.loads(text) == summary
    for key in ("ate", "rpe_frames", "rpe_metres", "kitti", "endpoint"):
        assert isinstance(summary[key], dict)
    assert type(summary["ate"]["rmse_m"]) is float
    assert summary["ate"]["rmse_m"] == pytest.approx(ate(est, gt).rmse)
    assert summary["num_poses"] == 150

    tiny = _straight_trajectory(0.5, 0.05)
    tiny_summary = evaluate(tiny, tiny)
    json.dumps(tiny_summary, allow_nan=False)
    assert tiny_summary["kitti"]["trans_pct"] is None
    with pytest.raises(ValueError, match="frame by frame"):
        evaluate(est, gt[:-1])


def test_rotation_helper_consistency() -> None:
    """The RPE rotation error uses se3.rotation_angle; sanity-check its degree conversion."""
    R = Rotation.from_rotvec([0.0, 0.0, np.radians(30.0)]).as_matrix()
    assert math.degrees(rotation_angle(R)) == pytest.approx(30.0)
