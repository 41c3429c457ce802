"""Tests of the stereo VO front end (vslam.frontend): binning, stereo, PnP, keyframes, tracker."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.config import ConfigError
from vslam.frames import StereoFrame
from vslam.frontend import (
    FrontendConfig,
    KeyframeDecision,
    KeyframePolicy,
    StereoTracker,
    detect_features,
    estimate_pose,
    match_stereo,
    refine_pose,
    track_features,
)
from vslam.frontend.calibrated_stereo import CalibratedStereo
from vslam.frontend.features import cell_index, fast_corners
from vslam.frontend.keyframe_stage import KeyframeStage
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import exp_se3, invert_se3, make_se3, pose_error, transform_points
from vslam.map.landmarks import MapPoints

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KITTI = DATA / "kitti_seqA"

W, H = 640, 240
CAM = StereoCamera(PinholeCamera(400.0, 400.0, 319.5, 119.5, W, H), 0.5)


# ----------------------------------------------------------------------------- helpers
def textured(width: int, height: int, seed: int) -> np.ndarray:
    """(height, width) uint8 image: smoothed seeded noise plus random rectangles and circles."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(128, 50, (height // 4 + 1, width // 4 + 1)).astype(np.float32)
    img = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    for _ in range(width * height // 1500):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        val = float(rng.integers(0, 256))
        if rng.random() < 0.5:
            w, h = int(rng.integers(4, 30)), int(rng.integers(4, 30))
            cv2.rectangle(img, (x, y), (x + w, y + h), val, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(3, 15)), val, -1)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.clip(img, 0, 255).astype(np.uint8)


def shift_image(img: np.ndarray, dx: float) -> np.ndarray:
    """img translated so that out(u, v) = img(u + dx, v) (dx px, sub-pixel, bilinear)."""
    M = np.float32([[1, 0, dx], [0, 1, 0]])
    return cv2.warpAffine(
        img,
        M,
        (img.shape[1], img.shape[0]),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT,
    )


def shift_right_of(left: np.ndarray, disp: float) -> np.ndarray:
    """Right image of a scene at constant disparity: right(u) = left(u + disp)."""
    return shift_image(left, disp)


class TwoPlaneScene:
    """Fronto-parallel textured planes at two depths (top band Z=6 m, bottom band Z=12 m).

    A camera at world x = tx (no rotation) sees each band as its texture shifted by fx * tx / Z,
    so left and right images (right camera at tx + baseline) are exact translations.
    """

    depths = (6.0, 12.0)

    def __init__(self, seed: int = 0) -> None:
        self.tex = [textured(W + 600, H, seed + k) for k in range(2)]

    def image(self, tx: float) -> np.ndarray:
        out = np.empty((H, W), np.uint8)
        for k, z in enumerate(self.depths):
            rows = slice(0, H // 2) if k == 0 else slice(H // 2, H)
            shifted = shift_image(self.tex[k], 100.0 + CAM.fx * tx / z)
            out[rows] = shifted[rows, :W]
        return out

    def frame(self, index: int, tx: float) -> StereoFrame:
        return StereoFrame(index, 0.1 * index, self.image(tx), self.image(tx + CAM.baseline))


def synthetic_config() -> FrontendConfig:
    return FrontendConfig.synthetic().with_(kf_min_tracked=30)


def kitti_frames(n: int) -> tuple[StereoCamera, list[StereoFrame], np.ndarray]:
    """First n kitti_seqA frames, its camera and (n, 4, 4) ground truth (skip without data)."""
    if not KITTI.is_dir():
        if os.environ.get("VSLAM_REQUIRE_DATA") == "1":
            pytest.fail(f"VSLAM_REQUIRE_DATA=1 but {KITTI} is missing")
        pytest.skip(f"real data not available at {KITTI}")
    P = np.loadtxt(KITTI / "calib.txt").reshape(2, 3, 4)
    fx, cx, cy = P[0, 0, 0], P[0, 0, 2], P[0, 1, 2]
    baseline = -P[1, 0, 3] / P[1, 0, 0]
    frames = []
    for i in range(n):
        left = cv2.imread(str(KITTI / "image_l" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(KITTI / "image_r" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
        frames.append(StereoFrame(i, 0.1 * i, left, right))
    h, w = frames[0].left.shape
    cam = StereoCamera(PinholeCamera(fx, fx, cx, cy, w, h), baseline)
    gt = np.loadtxt(KITTI / "poses.txt").reshape(-1, 3, 4)[:n]
    G = np.tile(np.eye(4), (n, 1, 1))
    G[:, :3] = gt
    return cam, frames, G


# ----------------------------------------------------------------------------- config
def test_presets_and_validation() -> None:
    for name in ("default", "kitti", "kitti_fast", "euroc", "synthetic"):
        cfg = FrontendConfig.preset(name)
        assert isinstance(cfg, FrontendConfig)
    assert FrontendConfig().grid_shape(1226, 370) == (9, 31)
    assert FrontendConfig(grid_rows=4, grid_cols=5).grid_shape(1226, 370) == (4, 5)
    with pytest.raises(ValueError):
        FrontendConfig(klt_win=8)
    with pytest.raises(ValueError):
        FrontendConfig(min_disparity=5.0, max_disparity=2.0)
    with pytest.raises(ConfigError, match="unknown front-end preset 'nope'"):
        FrontendConfig.preset("nope")
    assert FrontendConfig().max_depth(0.5) == pytest.approx(75.0)


# ----------------------------------------------------------------------------- features
def test_binning_spreads_features() -> None:
    img = textured(W, H, seed=1)
    cfg = FrontendConfig(grid_rows=4, grid_cols=8, per_cell=5, min_distance=6.0)
    f = detect_features(img, cfg)
    counts = np.bincount(cell_index(f.keypoints, W, H, 4, 8), minlength=32)
    assert counts.max() <= 5
    assert (counts > 0).mean() >= 0.9
    assert np.array_equal(counts, np.bincount(f.cells, minlength=32))
    # Radius NMS: no two kept corners closer than min_distance.
    d = np.linalg.norm(f.keypoints[:, None] - f.keypoints[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 6.0
    assert f.keypoints.dtype == np.float32 and f.responses.shape == (len(f),)
    # Existing features fill quotas and block new corners near them.
    existing = f.keypoints[::2].astype(np.float64)
    g = detect_features(img, cfg, existing=existing)
    both = np.bincount(cell_index(np.concatenate([existing, g.keypoints]), W, H, 4, 8))
    assert both.max() <= 5
    dist = np.linalg.norm(g.keypoints[:, None] - existing[None], axis=2)
    assert dist.min() >= 6.0


def test_masked_corners_are_the_whole_image_corners_in_the_mask() -> None:
    # FAST runs on the mask's bounding box only; it must find what the whole image finds there,
    # for masks in the interior, on the border and in a corner of the image.
    img = textured(W, H, seed=4)
    all_pts, all_resp = fast_corners(img, 10)
    for x, y, w, h in ((100, 60, 80, 50), (0, 0, 40, 30), (W - 25, H - 20, 25, 20), (5, 3, 3, 2)):
        mask = np.zeros((H, W), np.uint8)
        cv2.ellipse(mask, (x + w // 2, y + h // 2), (w // 2, h // 2), 0, 0, 360, 255, -1)
        inside = mask[all_pts[:, 1].astype(int), all_pts[:, 0].astype(int)] > 0
        pts, resp = fast_corners(img, 10, mask)
        assert inside.sum() > 0 or (w, h) == (3, 2)
        want = np.lexsort((all_pts[inside, 1], all_pts[inside, 0]))
        got = np.lexsort((pts[:, 1], pts[:, 0]))
        assert np.array_equal(pts[got], all_pts[inside][want])
        assert np.array_equal(resp[got], all_resp[inside][want])
    empty = fast_corners(img, 10, np.zeros((H, W), np.uint8))
    assert empty[0].shape == (0, 2) and empty[1].shape == (0,)


def test_detect_on_degenerate_images() -> None:
    cfg = FrontendConfig()
    for img in (np.zeros((H, W), np.uint8), np.full((H, W), 200, np.uint8)):
        assert len(detect_features(img, cfg)) == 0
    assert len(detect_features(np.zeros((0, 0), np.uint8), cfg)) == 0


# ----------------------------------------------------------------------------- stereo
def test_stereo_recovers_constant_shift() -> None:
    left = textured(W, H, seed=2)
    cfg = FrontendConfig()
    kp = detect_features(left, cfg).keypoints
    for disp in (7.0, 3.4):
        right = shift_right_of(left, disp)
        sm = match_stereo(left, right, kp, cfg)
        inside = kp[:, 0] > disp + 12
        ok = sm.valid & inside
        assert ok.sum() >= 0.9 * inside.sum()
        np.testing.assert_allclose(sm.disparity[ok], disp, atol=0.2)
        np.testing.assert_array_equal(sm.measurements[:, 2], kp[:, 1])
        assert np.isnan(sm.measurements[~sm.valid, 1]).all()


def test_stereo_two_planes_and_rejects_nonpositive() -> None:
    scene = TwoPlaneScene(seed=3)
    frame = scene.frame(0, 0.0)
    cfg = FrontendConfig()
    kp = detect_features(frame.left, cfg).keypoints
    sm = match_stereo(frame.left, frame.right, kp, cfg)
    expected = np.where(
        kp[:, 1] < H // 2, CAM.fx * CAM.baseline / 6.0, CAM.fx * CAM.baseline / 12.0
    )
    away = np.abs(kp[:, 1] - H // 2) > 8
    ok = sm.valid & away
    assert ok.sum() >= 0.8 * away.sum()
    err = np.abs(sm.disparity[ok] - expected[ok])
    # Near the depth discontinuity the coarse pyramid levels can lock onto the other plane and
    # still pass the left-right check; RANSAC removes those later. Allow a 1 % tail.
    assert np.median(err) < 0.05
    assert (err < 0.2).mean() >= 0.99
    # Identical images (disparity 0) and a negative disparity are rejected.
    assert not match_stereo(frame.left, frame.left, kp, cfg).valid.any()
    neg = shift_right_of(frame.left, -4.0)
    assert match_stereo(frame.left, neg, kp, cfg).valid.sum() <= 0.01 * len(kp)


# ----------------------------------------------------------------------------- tracking
def test_klt_tracking_with_prediction() -> None:
    img0 = textured(W, H, seed=5)
    img1 = shift_image(img0, -11.3)  # content moves right by 11.3 px
    cfg = FrontendConfig()
    kp = detect_features(img0, cfg).keypoints
    kp = kp[kp[:, 0] < W - 30]
    pred = kp + np.float32([11.0, 0.0])
    pts, ok = track_features(img0, img1, kp, cfg, pred)
    assert ok.mean() > 0.9
    err = np.linalg.norm(pts[ok] - kp[ok] - np.float32([11.3, 0.0]), axis=1)
    assert np.median(err) < 0.03
    assert (err < 0.1).mean() >= 0.97 and (err < 0.3).mean() >= 0.995
    # A blank image tracks nothing.
    _, ok_blank = track_features(img0, np.zeros_like(img0), kp, cfg, pred)
    assert not ok_blank.any()


# ----------------------------------------------------------------------------- pose
def _pnp_problem(seed: int, outlier_frac: float = 0.3):
    rng = np.random.default_rng(seed)
    n = 200
    world_from_cam = exp_se3([0.05, -0.1, 0.02, 1.0, -0.5, 2.0])
    pc = np.stack([rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(3, 40, n)], axis=1)
    pw = transform_points(world_from_cam, pc)
    meas = CAM.project(pc)
    outlier = rng.random(n) < outlier_frac
    k = int(outlier.sum())
    meas[outlier, 0] = rng.uniform(0, W, k)
    meas[outlier, 2] = rng.uniform(0, H, k)
    meas[outlier, 1] = meas[outlier, 0] - rng.uniform(1, 60, k)
    return world_from_cam, pw, meas, outlier


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_recovers_pose_and_flags_outliers(seed: int) -> None:
    truth, pw, meas, outlier = _pnp_problem(seed)
    cfg = FrontendConfig()
    est = estimate_pose(pw, meas, CAM, cfg)
    assert est.success
    dt, dr = pose_error(est.world_from_cam, truth)
    assert dt < 1e-6 and dr < 1e-7
    assert not est.inliers[outlier].any()
    assert est.inliers[~outlier].all()
    assert est.num_inliers == int((~outlier).sum())
    # Monocular-only observations work too (NaN uR), and (u, v) input is accepted.
    est2 = estimate_pose(pw, meas[:, [0, 2]], CAM, cfg)
    assert est2.success and pose_error(est2.world_from_cam, truth)[0] < 1e-6
    # Repeatable.
    est3 = estimate_pose(pw, meas, CAM, cfg)
    np.testing.assert_array_equal(est3.world_from_cam, est.world_from_cam)


def test_ransac_fails_gracefully() -> None:
    cfg = FrontendConfig()
    prior = make_se3(np.eye(3), [1.0, 2.0, 3.0])
    rng = np.random.default_rng(7)
    pw = rng.uniform(-5, 5, (40, 3)) + [0, 0, 20]
    junk = np.stack([rng.uniform(0, W, 40), rng.uniform(0, W, 40), rng.uniform(0, H, 40)], 1)
    est = estimate_pose(pw, junk, CAM, cfg, prior_world_from_cam=prior)
    assert not est.success
    np.testing.assert_array_equal(est.world_from_cam, prior)
    assert not estimate_pose(pw[:3], junk[:3], CAM, cfg).success


def test_refine_pose_converges_from_perturbation() -> None:
    truth, pw, meas, outlier = _pnp_problem(3, outlier_frac=0.0)
    start = exp_se3([0.01, -0.01, 0.02, 0.2, -0.1, 0.3]) @ truth
    refined = refine_pose(start, pw, meas, CAM, iterations=10)
    dt, dr = pose_error(refined, truth)
    assert dt < 1e-8 and dr < 1e-9


def test_refine_pose_ignores_unusable_rows() -> None:
    # Rows behind the camera, with NaN positions or NaN pixels weigh nothing; monocular rows
    # (NaN uR) count with (uL, v) only.
    truth, pw, meas, _ = _pnp_problem(5, outlier_frac=0.0)
    meas = meas.copy()
    meas[::4, 1] = np.nan
    start = exp_se3([0.01, -0.01, 0.02, 0.2, -0.1, 0.3]) @ truth
    clean = refine_pose(start, pw, meas, CAM, iterations=6)
    behind = transform_points(truth, np.array([[0.5, 0.2, -4.0], [1.0, -0.3, -10.0]]))
    bad_pw = np.concatenate([pw, behind, np.full((2, 3), np.nan), pw[:2]])
    bad_meas = np.concatenate([meas, meas[:2], meas[:2], np.full((2, 3), np.nan)])
    noisy = refine_pose(start, bad_pw, bad_meas, CAM, iterations=6)
    assert np.isfinite(noisy).all()
    assert np.allclose(noisy, clean, atol=1e-9)
    dt, dr = pose_error(clean, truth)
    assert dt < 1e-8 and dr < 1e-6  # arccos near 1 resolves ~3e-8 rad


# ----------------------------------------------------------------------------- keyframes
def test_keyframe_policy_triggers() -> None:
    pol = KeyframePolicy(
        min_tracked_ratio=0.5, min_tracked=50, max_translation=1.0, max_rotation_deg=5.0, max_gap=4
    )
    I4 = np.eye(4)
    assert not pol.decide(100, 150, I4, 1)
    assert pol.decide(70, 150, I4, 1).reason == "tracked_ratio"
    assert pol.decide(40, 60, I4, 1).reason == "min_tracked"
    assert pol.decide(100, 150, make_se3(np.eye(3), [0, 0, 1.5]), 1).reason == "translation"
    rot = exp_se3([0, np.radians(6.0), 0, 0, 0, 0])
    assert pol.decide(100, 150, rot, 1).reason == "rotation"
    assert pol.decide(100, 150, I4, 4).reason == "max_gap"
    cfg_pol = KeyframePolicy.from_config(FrontendConfig(kf_max_gap=7))
    assert cfg_pol.max_gap == 7


def test_keyframe_policy_back_pressure_defers_motion_keyframes_only() -> None:
    """While mapping is busy, a keyframe the motion asks for waits (and says which trigger
    it put off) until the motion is twice the threshold; one that tracking needs does not."""
    pol = KeyframePolicy(
        min_tracked_ratio=0.5, min_tracked=50, max_translation=1.0, max_rotation_deg=5.0, max_gap=4
    )
    I4 = np.eye(4)
    ahead = make_se3(np.eye(3), [0, 0, 1.5])
    busy = pol.decide(100, 150, ahead, 1, mapping_busy=True)
    assert not busy and busy.deferred == "translation"
    assert pol.decide(100, 150, ahead, 1).reason == "translation"  # idle: at once
    far = pol.decide(100, 150, make_se3(np.eye(3), [0, 0, 2.5]), 1, mapping_busy=True)
    assert far.is_keyframe and far.reason == "translation" and far.deferred == ""
    turned = exp_se3([0, np.radians(6.0), 0, 0, 0, 0])
    assert pol.decide(100, 150, turned, 1, mapping_busy=True).deferred == "rotation"
    assert pol.decide(100, 150, I4, 4, mapping_busy=True).deferred == "max_gap"
    assert pol.decide(100, 150, I4, 8, mapping_busy=True).reason == "max_gap"
    # Tracking thins out: a keyframe now, busy or not.
    assert pol.decide(70, 150, ahead, 1, mapping_busy=True).reason == "tracked_ratio"
    assert pol.decide(40, 60, I4, 1, mapping_busy=True).reason == "min_tracked"
    assert pol.decide(100, 150, I4, 1, mapping_busy=True) == KeyframeDecision(False, "")


def test_keyframe_stage_new_landmarks_and_refinding_the_local_map() -> None:
    """A map-starting keyframe triangulates its corners at their true depths under ids from
    `reserve_ids` on; a keyframe 0.1 m further re-finds them in the local map under those
    ids, and reports as new only the corners it did not re-find, under fresh ids."""
    scene = TwoPlaneScene(seed=4)
    cfg = synthetic_config()
    stage = KeyframeStage(CAM, cfg, CalibratedStereo(CAM, cfg))
    stage.reserve_ids(1000)
    timings = {"detect": 0.0, "stereo": 0.0}
    frame = scene.frame(0, 0.0)
    first = stage.start(frame, np.eye(4), stage.triangulate(frame, np.eye(4), timings), timings)
    n = len(first.new_landmark_ids)
    assert n >= cfg.min_init_landmarks and first.num_refound == 0
    np.testing.assert_array_equal(first.new_landmark_ids, 1000 + np.arange(n))
    np.testing.assert_array_equal(first.observation_ids, first.new_landmark_ids)
    np.testing.assert_array_equal(first.landmarks.ids, first.new_landmark_ids)
    assert first.observation_descriptors.shape == (n, 32) and len(first.mono_ids) == 0
    v = first.observations[:, 2]
    away = np.abs(v - H / 2) > 10  # clear of the step between the two planes
    true_z = np.where(v < H / 2, *TwoPlaneScene.depths)
    np.testing.assert_allclose(first.new_landmark_positions[away, 2], true_z[away], rtol=0.03)
    assert timings["detect"] > 0 and timings["local_map"] > 0

    stage.local_map = MapPoints(
        first.observation_ids, first.new_landmark_positions, first.observation_descriptors
    )
    pose = make_se3(np.eye(3), [0.1, 0.0, 0.0])
    frame = scene.frame(1, 0.1)
    second = stage.start(frame, pose, stage.triangulate(frame, pose, timings), timings)
    refound = np.setdiff1d(second.observation_ids, second.new_landmark_ids)
    assert second.num_refound == len(refound) > 0.5 * n
    assert set(refound.tolist()) <= set(first.new_landmark_ids.tolist())
    assert second.new_landmark_ids.min(initial=1000 + n) >= 1000 + n
    assert len(np.unique(second.observation_ids)) == len(second.observation_ids)


# ----------------------------------------------------------------------------- tracker
def _run_scene(frames: list[StereoFrame], cfg: FrontendConfig | None = None):
    tracker = StereoTracker(CAM, cfg or synthetic_config())
    return tracker, [tracker.process(f) for f in frames]


def test_tracker_synthetic_lateral_motion() -> None:
    scene = TwoPlaneScene(seed=10)
    step = 0.15
    frames = [scene.frame(i, step * i) for i in range(8)]
    tracker, res = _run_scene(frames)
    assert res[0].status == "initialized" and res[0].is_keyframe
    assert all(r.status == "tracking" for r in res[1:])
    for i, r in enumerate(res):
        # Camera moves along +x (world = first camera).
        np.testing.assert_allclose(r.world_from_cam[:3, 3], [step * i, 0, 0], atol=0.02)
        assert pose_error(r.world_from_cam, make_se3(np.eye(3), [step * i, 0, 0]))[1] < 2e-3
    # Keyframe outputs are consistent; ids unique and increasing.
    all_new = np.concatenate([r.new_landmark_ids for r in res])
    assert np.array_equal(all_new, np.arange(all_new.size))
    for r in res:
        assert r.observations.shape == (r.observation_ids.size, 3)
        assert r.new_landmark_positions.shape == (r.new_landmark_ids.size, 3)
        assert r.mono_uv.shape == (r.mono_ids.size, 2)
        assert set(r.timings_ms) >= {"detect", "stereo", "track", "ransac", "total"}
        if not r.is_keyframe:
            assert r.observation_ids.size == 0 and r.new_landmark_ids.size == 0
            assert r.previous_keyframe_index == -1 and r.previous_keyframe_from_cam is None
        elif r.index > 0:
            prev = res[r.previous_keyframe_index]
            assert prev.is_keyframe and prev.index < r.index
            np.testing.assert_allclose(
                prev.world_from_cam @ r.previous_keyframe_from_cam, r.world_from_cam, atol=1e-9
            )
        else:
            assert np.isin(r.new_landmark_ids, r.observation_ids).all()
            # Stereo observations agree with the landmark positions through the pose.
            idx = np.searchsorted(r.new_landmark_ids, r.observation_ids)
            new = np.isin(r.observation_ids, r.new_landmark_ids)
            pc = transform_points(invert_se3(r.world_from_cam), r.new_landmark_positions[idx[new]])
            np.testing.assert_allclose(CAM.project(pc), r.observations[new], atol=1e-6)
    assert res[0].new_landmark_ids.size >= 100
    # Determinism.
    _, res2 = _run_scene(frames)
    for a, b in zip(res, res2, strict=True):
        np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)


def test_tracker_loss_and_recovery_synthetic() -> None:
    scene = TwoPlaneScene(seed=11)
    rng = np.random.default_rng(0)
    step = 0.15
    frames = [scene.frame(i, step * i) for i in range(14)]
    blank = np.zeros((H, W), np.uint8)
    noise = rng.integers(0, 256, (H, W), dtype=np.uint8)
    flat = np.full((H, W), 90, np.uint8)
    frames[3] = StereoFrame(3, 0.3, blank, blank)
    for i, img in ((7, noise), (8, flat), (9, blank), (10, blank)):
        frames[i] = StereoFrame(i, 0.1 * i, img, img.copy())
    tracker, res = _run_scene(frames)
    status = [r.status for r in res]
    assert status[3] == "lost"
    assert status[4] == "tracking"  # re-tracked from the last good frame
    assert all(s == "lost" for s in status[7:11])
    assert status[11] == "reinitialized" and res[11].is_keyframe and res[11].segment == 1
    assert res[11].previous_keyframe_from_cam is not None  # odometry joining the new segment
    assert res[11].new_landmark_ids.min() > max(
        r.new_landmark_ids.max(initial=-1) for r in res[:11]
    )
    assert all(s == "tracking" for s in status[12:])
    for r in res:
        assert r.world_from_cam.shape == (4, 4) and np.isfinite(r.world_from_cam).all()
    # Lost frames carry the motion prior; the new segment is joined by it.
    np.testing.assert_allclose(res[3].world_from_cam[:3, 3], [3 * step, 0, 0], atol=0.03)
    np.testing.assert_allclose(res[13].world_from_cam[:3, 3], [13 * step, 0, 0], atol=0.1)


def test_tracker_dropped_frames_use_timestamps() -> None:
    scene = TwoPlaneScene(seed=15)
    step = 0.15
    indices = [0, 1, 2, 4, 5, 8, 9]
    frames = [scene.frame(i, step * i) for i in indices]
    _, res = _run_scene(frames, synthetic_config().with_(wide_retry=False))
    assert all(r.status == "tracking" for r in res[1:])
    for i, r in zip(indices, res, strict=True):
        np.testing.assert_allclose(r.world_from_cam[:3, 3], [step * i, 0, 0], atol=0.02)


def test_tracker_camera_without_size_and_size_mismatch() -> None:
    scene = TwoPlaneScene(seed=14)
    cam = StereoCamera(PinholeCamera(CAM.fx, CAM.fx, CAM.left.cx, CAM.left.cy), CAM.baseline)
    tracker = StereoTracker(cam, synthetic_config())
    assert tracker.process(scene.frame(0, 0.0)).status == "initialized"
    assert tracker.camera.width == W and tracker.camera.height == H
    small = np.zeros((H // 2, W // 2), np.uint8)
    assert tracker.process(StereoFrame(1, 0.1, small, small)).status == "lost"
    assert tracker.process(scene.frame(2, 0.2)).status == "tracking"


def test_tracker_never_raises_on_bad_first_frames() -> None:
    scene = TwoPlaneScene(seed=12)
    blank = np.zeros((H, W), np.uint8)
    frames = [StereoFrame(0, 0.0, blank, blank), scene.frame(1, 0.0), scene.frame(2, 0.1)]
    tracker, res = _run_scene(frames[:1])
    assert res[0].status == "not_initialized" and res[0].world_from_cam is None
    assert res[0].cam_from_world is None and not tracker.initialized
    assert tracker.world_from_cam is None  # no pose until a frame starts the map
    res += [tracker.process(f) for f in frames[1:]]
    assert [r.status for r in res] == ["not_initialized", "initialized", "tracking"]
    np.testing.assert_allclose(res[1].world_from_cam, np.eye(4))  # the map starts here


#: The front-end module that calls each function `_inject` replaces.
_CALLER = {"estimate_pose": "tracker", "detect_features": "keyframe_stage"}


def _inject(monkeypatch: pytest.MonkeyPatch, name: str, error: Exception | None) -> None:
    """Make the tracker's `name` (a function it calls per frame) raise `error`, or, with None,
    a real cv2.error from OpenCV (KLT between images of different sizes)."""

    def failing(*args: object, **kwargs: object) -> object:
        if error is not None:
            raise error
        small = np.zeros((8, 8), np.uint8)
        pts = np.zeros((1, 1, 2), np.float32)
        return cv2.calcOpticalFlowPyrLK(small, np.zeros((9, 9), np.uint8), pts, None)

    monkeypatch.setattr(f"vslam.frontend.{_CALLER[name]}.{name}", failing)


@pytest.mark.parametrize("error", [ValueError("bug"), TypeError("bug"), KeyError("bug")])
@pytest.mark.parametrize("name", ["estimate_pose", "detect_features"])
def test_tracker_lets_python_bugs_surface(
    monkeypatch: pytest.MonkeyPatch, name: str, error: Exception
) -> None:
    """Only what OpenCV and NumPy raise on degenerate data makes a frame lost; a bug raises."""
    scene = TwoPlaneScene(seed=12)
    tracker = StereoTracker(CAM, synthetic_config())
    if name == "estimate_pose":  # runs on every tracked frame; detect_features at the start
        tracker.process(scene.frame(0, 0.0))
    _inject(monkeypatch, name, error)
    with pytest.raises(type(error), match="bug"):
        tracker.process(scene.frame(1, 0.1))


def test_tracker_opencv_failure_marks_the_frame_lost(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = TwoPlaneScene(seed=12)
    tracker = StereoTracker(CAM, synthetic_config())
    _inject(monkeypatch, "detect_features", None)
    first = tracker.process(scene.frame(0, 0.0))
    assert first.status == "not_initialized"  # before the map: no pose rather than lost
    monkeypatch.undo()
    assert tracker.process(scene.frame(1, 0.0)).status == "initialized"
    _inject(monkeypatch, "estimate_pose", None)
    assert tracker.process(scene.frame(2, 0.1)).status == "lost"
    monkeypatch.undo()
    assert tracker.process(scene.frame(3, 0.15)).status == "tracking"


@pytest.mark.data
@pytest.mark.parametrize("kind", ["black", "white", "noise", "flipped"])
def test_tracker_kitti_degenerate_frames(kind: str) -> None:
    """Genuinely unusable real frames: not initialised at the start, lost mid-sequence."""
    cam, frames, _ = kitti_frames(4)
    rng = np.random.default_rng(3)
    left = frames[1].left
    bad = {
        "black": lambda: np.zeros_like(left),
        "white": lambda: np.full_like(left, 255),
        "noise": lambda: rng.integers(0, 256, left.shape, dtype=np.uint8),
        "flipped": lambda: left[::-1, ::-1].copy(),
    }[kind]
    tracker = StereoTracker(cam, FrontendConfig.kitti())
    start = tracker.process(StereoFrame(0, 0.0, bad(), bad()))
    assert start.status == "not_initialized" and start.world_from_cam is None
    assert tracker.process(frames[0]).status == "initialized"
    mid = tracker.process(StereoFrame(1, 0.1, bad(), bad()))
    assert mid.status == "lost" and np.isfinite(mid.world_from_cam).all()
    assert tracker.process(frames[2]).status in ("tracking", "reinitialized")


def test_update_map_rebases_pose_and_landmarks() -> None:
    scene = TwoPlaneScene(seed=13)
    step = 0.15
    frames = [scene.frame(i, step * i) for i in range(6)]
    tracker, res = _run_scene(frames[:4])
    kf = tracker.last_keyframe_index
    kf_pose = next(r.world_from_cam for r in res if r.index == kf)
    delta = exp_se3([0.0, 0.02, 0.0, 0.5, 0.0, 0.1])
    ids = tracker.landmark_ids
    positions = transform_points(delta, tracker.landmark_positions)
    before = tracker.world_from_cam
    tracker.update_map({kf: delta @ kf_pose}, (ids, positions))
    np.testing.assert_allclose(tracker.world_from_cam, delta @ before, atol=1e-12)
    np.testing.assert_allclose(tracker.landmark_positions, positions)
    r4 = tracker.process(frames[4])
    assert r4.status == "tracking"
    expected = delta @ make_se3(np.eye(3), [4 * step, 0, 0])
    dt, dr = pose_error(r4.world_from_cam, expected)
    assert dt < 0.02 and dr < 2e-3
    # Single-matrix and dict forms; removing landmarks.
    tracker.update_map(tracker.world_from_cam, {int(ids[0]): positions[0]})
    n = tracker.landmark_ids.size
    tracker.remove_landmarks(tracker.landmark_ids[:10])
    assert tracker.landmark_ids.size == n - 10


# ----------------------------------------------------------------------------- real data
@pytest.mark.data
def test_tracker_on_kitti_frames() -> None:
    cam, frames, G = kitti_frames(6)
    tracker = StereoTracker(cam, FrontendConfig.kitti())
    res = [tracker.process(f) for f in frames]
    assert res[0].status == "initialized"
    assert all(r.status == "tracking" for r in res[1:])
    assert res[0].new_landmark_ids.size >= 500
    assert min(r.num_inliers for r in res[1:]) >= 200
    for i in range(1, len(res)):
        step = invert_se3(res[i - 1].world_from_cam) @ res[i].world_from_cam
        step_gt = invert_se3(G[i - 1]) @ G[i]
        assert 0.8 < step[2, 3] < 1.4  # forward motion along the optical axis
        dt, dr = pose_error(step, step_gt)
        assert dt < 0.05 and np.degrees(dr) < 0.3
    dt, _ = pose_error(res[-1].world_from_cam, G[5])
    assert dt < 0.15


@pytest.mark.data
def test_tracker_kitti_blank_frame() -> None:
    cam, frames, _ = kitti_frames(7)
    blank = np.zeros_like(frames[0].left)
    frames[3] = StereoFrame(3, 0.3, blank, blank)
    tracker = StereoTracker(cam, FrontendConfig.kitti())
    res = [tracker.process(f) for f in frames]
    assert res[3].status == "lost"
    assert all(r.status in ("tracking", "reinitialized") for r in res[4:])
    assert res[6].world_from_cam[2, 3] > 6.0
