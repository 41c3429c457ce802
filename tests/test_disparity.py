"""Online disparity-offset estimation (vslam.frontend.disparity) and the back end's re-expression
of its stereo measurements (vslam.backend.recalibrate), on synthetic scenes with exact truth."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from conftest import SAMPLE

from vslam.backend import BackendConfig, Isam2Backend
from vslam.config import ConfigError
from vslam.eval import ate, path_length
from vslam.frontend.disparity import DisparityConfig, DisparityOffsetEstimator
from vslam.geometry.se3 import exp_se3, invert_se3, transform_points
from vslam.io import FolderSequence
from vslam.pipeline.pipeline import Pipeline, PipelineConfig
from vslam.synthetic import kitti_like_camera, trajectory_scene
from vslam.synthetic.variants import disparity_offset

CAM = kitti_like_camera()


def street_points(rng: np.random.Generator, n: int = 600) -> np.ndarray:
    """(n, 3) points ahead of a forward-looking camera, 4..60 m deep, as on a road."""
    z = rng.uniform(4.0, 60.0, n)
    x = rng.uniform(-0.6, 0.6, n) * z
    y = rng.uniform(-0.2, 0.15, n) * z
    return np.stack([x, y, z], axis=1)


def stereo_pair(
    offset: float, noise: float, seed: int, forward: float = 3.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Raw (uL, uR, v) of the same points in keyframes a and b (b `forward` m ahead, turned 3
    degrees), with `offset` px added to every disparity and Gaussian noise; a_from_b true."""
    rng = np.random.default_rng(seed)
    pts_a = street_points(rng)
    a_from_b = exp_se3(np.array([0.0, np.radians(3.0), 0.0, 0.1, 0.0, forward]))
    pts_b = transform_points(invert_se3(a_from_b), pts_a)
    meas = []
    for pts in (pts_a, pts_b):
        m = CAM.project(pts)
        m[:, 1] -= offset  # disparity uL - uR grows by `offset`
        meas.append(m + rng.normal(0.0, noise, m.shape))
    ok = np.all([CAM.left.in_image(m[:, [0, 2]]) for m in meas], axis=0) & np.isfinite(
        meas[1][:, 1]
    )
    return meas[0][ok], meas[1][ok], a_from_b, pts_a[ok]


@pytest.mark.parametrize("offset", [-1.0, 0.6, 1.5])
def test_one_pair_recovers_a_disparity_offset(offset: float) -> None:
    raw_a, raw_b, a_from_b, _ = stereo_pair(offset, noise=0.3, seed=1)
    est = DisparityOffsetEstimator(CAM, DisparityConfig(significance=0.0, settled_pairs=10))
    pair = est.add_pair(raw_a, raw_b, a_from_b)
    assert pair is not None and pair.points == 200  # at most max_points
    # The correction adds minus the rig's offset back.
    assert pair.offset == pytest.approx(-offset, abs=0.12)
    assert 0 < pair.sigma < 0.1
    assert est.offset == pytest.approx(pair.offset)
    for seed in range(2, 7):  # more pairs: the applied offset is their mean
        est.add_pair(*stereo_pair(offset, noise=0.3, seed=seed)[:3])
    assert est.num_pairs == 6 and est.offset == pytest.approx(-offset, abs=0.08)
    corrected = est.correct(raw_b)
    np.testing.assert_allclose(corrected[:, 1], raw_b[:, 1] - est.offset)
    np.testing.assert_allclose(est.raw(corrected), raw_b)


def test_a_calibrated_rig_keeps_a_zero_offset() -> None:
    est = DisparityOffsetEstimator(CAM)
    for seed in range(15):
        pair = est.add_pair(*stereo_pair(0.0, noise=0.3, seed=10 + seed)[:3])
        assert pair is None or abs(pair.offset) < 0.12
    # Settled after 5 pairs: then only every 5th keyframe pair is measured.
    assert est.num_pairs == 7 and est.offset == 0.0 and est.sigma < 0.05


def test_the_pose_guess_need_not_be_exact_and_outliers_do_not_count() -> None:
    raw_a, raw_b, a_from_b, _ = stereo_pair(-1.0, noise=0.3, seed=2)
    rng = np.random.default_rng(5)
    bad = rng.random(raw_b.shape[0]) < 0.1
    raw_b[bad, 0] += rng.uniform(-40, 40, int(bad.sum()))
    guess = a_from_b @ exp_se3(np.array([0.01, -0.01, 0.005, 0.1, 0.05, -0.2]))
    pair = DisparityOffsetEstimator(CAM, DisparityConfig(significance=0.0)).add_pair(
        raw_a, raw_b, guess
    )
    assert pair is not None and pair.offset == pytest.approx(1.0, abs=0.1)


def test_pairs_that_cannot_tell_give_nothing() -> None:
    est = DisparityOffsetEstimator(CAM)
    raw_a, raw_b, a_from_b, _ = stereo_pair(-1.0, noise=0.3, seed=3, forward=0.5)
    assert est.add_pair(raw_a, raw_b, a_from_b) is None  # under two baselines of motion
    raw_a, raw_b, a_from_b, _ = stereo_pair(-1.0, noise=0.3, seed=3)
    assert est.add_pair(raw_a[:20], raw_b[:20], a_from_b) is None  # too few points
    raw_b[:, 1] = np.nan
    assert est.add_pair(raw_a, raw_b, a_from_b) is None  # no right matches
    assert est.num_pairs == 0 and est.offset == 0.0


@pytest.mark.parametrize(
    "changes",
    [
        {"max_offset": 0.0},
        {"grid_step": 0.4},
        {"min_points": 3},
        {"significance": -1.0},
        {"backfill_keyframes": -1},
        {"huber_delta": 0.0},
    ],
)
def test_bad_config_is_refused(changes: dict) -> None:
    with pytest.raises(ConfigError):
        DisparityConfig().with_(**changes)


def test_back_end_re_expresses_its_stereo_measurements() -> None:
    """Keyframes mapped with a 0.3 px disparity error, then shifted: the solution of a back end
    that had the right measurements from the start."""
    poses = [np.eye(4)]
    for _ in range(15):  # 1.5 m steps along a gentle bend
        poses.append(poses[-1] @ exp_se3(np.array([0.0, np.radians(1.0), 0.0, 0.0, 0.0, 1.5])))
    scene = trajectory_scene(np.array(poses), landmarks_per_metre=30.0, pixel_noise=0.3, seed=4)
    gt = scene.world_from_cam
    # No odometry ties: they would carry the biased relative poses along.
    config = BackendConfig(min_pose_observations=0)

    def build(bias: float) -> Isam2Backend:
        backend = Isam2Backend(scene.camera, config)
        for k, obs in enumerate(scene.frames):
            meas = obs.stereo.copy()
            meas[:, 1] += bias  # disparity uL - uR smaller by `bias`
            backend.add_keyframe(k, gt[k], obs.landmark_ids, meas)
            backend.update()
        return backend

    def error(backend: Isam2Backend) -> float:
        return ate(np.array([backend.pose(k) for k in range(len(gt))]), gt).rmse

    biased, clean = build(0.3), build(0.0)
    slots = biased.solver.factor_slots()
    in_solver = sum(
        slots.exists(i) and isinstance(slots.at(i), gtsam.GenericStereoFactor3D)
        for i in range(slots.size())
    )
    before = error(biased)
    assert in_solver > 1000 and before > 3 * error(clean)
    assert biased.shift_disparities(0.3) == in_solver
    biased.update()
    assert error(biased) == pytest.approx(error(clean), abs=1e-3)
    assert biased.shift_disparities(0.0) == 0


@pytest.fixture(scope="module")
def sample() -> FolderSequence:
    return FolderSequence(SAMPLE)


def test_pipeline_holds_metric_scale_under_a_disparity_offset(sample: FolderSequence) -> None:
    """The bundled render with its right images shifted 1 px (disparity -1 px): the estimate
    finds the offset, and scale holds; without the estimate the path is ~10 % too long."""
    seq = disparity_offset(sample, -1.0)
    gt = np.asarray(seq.groundtruth)
    config = PipelineConfig.preset("synthetic")
    on = Pipeline(seq.camera, config)
    result = on.run(seq)
    assert on.tracker.disparity.offset == pytest.approx(1.0, abs=0.1)
    assert abs(path_length(result.world_from_cam) / path_length(gt) - 1) < 0.01
    assert ate(result.world_from_cam, gt).rmse < 0.015
    off_cfg = config.with_(frontend=config.frontend.with_(disparity=DisparityConfig(enabled=False)))
    off = Pipeline(seq.camera, off_cfg).run(seq)
    assert path_length(off.world_from_cam) / path_length(gt) - 1 > 0.05
