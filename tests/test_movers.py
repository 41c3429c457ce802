"""Mover detection on synthetic point scenes: static points plus rigid moving clusters, projected
to noisy stereo measurements frame after frame, with exact ego poses."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.config import ConfigError
from vslam.frontend import StereoTracker, track_features
from vslam.frontend.config import FrontendConfig, MoverConfig
from vslam.frontend.mover_motion import cluster_points, fit_rigid, motion_ransac
from vslam.frontend.mover_regions import hull_region, pixels_in
from vslam.frontend.movers import MoverDetector
from vslam.geometry.se3 import exp_se3, invert_se3, make_se3, transform_points
from vslam.io import open_sequence
from vslam.synthetic.render import RenderConfig, write_sequence
from vslam.synthetic.scenes import kitti_like_camera

DT = 0.1


@dataclass
class Cluster:
    """Points on the faces of a box moving at a constant velocity (m/s) and yaw rate."""

    points: np.ndarray  # (P, 3) at frame 0, world
    velocity: np.ndarray  # (3,)
    yaw_rate: float = 0.0  # rad/s about the world y axis (down in camera terms)

    def at(self, k: int) -> np.ndarray:
        c0 = self.points.mean(axis=0)
        angle = self.yaw_rate * k * DT
        R = exp_se3(np.array([0.0, angle, 0.0, 0.0, 0.0, 0.0]))[:3, :3]
        return (self.points - c0) @ R.T + c0 + self.velocity * k * DT


def box_points(rng: np.random.Generator, centre: tuple[float, float, float], size: float, n: int):
    """`n` points on the faces of a cube of edge `size` about `centre`."""
    p = rng.uniform(-0.5, 0.5, size=(n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = rng.choice([-0.5, 0.5], n)
    return p * size + np.asarray(centre)


def ego_pose(k: int) -> np.ndarray:
    """Forward 1 m per frame along the camera's z, turning slowly."""
    return make_se3(exp_se3(np.array([0, 0.01 * k, 0, 0, 0, 0]))[:3, :3], [0.1 * k, 0, 1.0 * k])


def run_scene(
    clusters: list[Cluster], num_frames: int = 12, seed: int = 0, sigma: float = 0.3
) -> tuple[list, list[np.ndarray], int]:
    """Feed every point visible in two consecutive frames to `MoverDetector.detect`.

    Returns per frame (objects, labels of the points fed (-1 static, else cluster index),
    candidate_is_mover mask, true world positions of the points fed) and the clusters.
    """
    rng = np.random.default_rng(seed)
    cam = kitti_like_camera()
    static = np.column_stack(
        [rng.uniform(-20, 20, 1500), rng.uniform(-4, 2, 1500), rng.uniform(4, 80, 1500)]
    )
    detector = MoverDetector(cam, FrontendConfig.kitti())
    frames = []
    prev = None
    for k in range(num_frames):
        pts = [static] + [c.at(k) for c in clusters]
        labels = np.concatenate([np.full(len(p), i - 1) for i, p in enumerate(pts)])
        pw = np.concatenate(pts)
        pc = transform_points(invert_se3(ego_pose(k)), pw)
        meas = cam.project(pc) + rng.normal(0, sigma, (len(pw), 3))
        seen = (pc[:, 2] > 2) & cam.left.in_image(meas[:, [0, 2]]) & (meas[:, 1] > 0)
        if prev is not None:
            both = seen & prev[1]
            upd = detector.detect(
                k, k * DT, ego_pose(k - 1), ego_pose(k), prev[0][both], meas[both]
            )
            frames.append((upd.objects, labels[both], upd.candidate_is_mover, pw[both]))
        prev = (meas, seen)
    return frames, clusters


def test_detector_finds_each_cluster_with_its_velocity() -> None:
    rng = np.random.default_rng(3)
    clusters = [
        Cluster(box_points(rng, (-4.0, 0.0, 18.0), 2.0, 60), np.array([0.0, 0.0, 6.0])),
        Cluster(box_points(rng, (6.0, 0.0, 25.0), 2.0, 60), np.array([-3.0, 0.0, 0.0]), 0.3),
        # Same motion as the first one, 8 m to its left: must be a separate object.
        Cluster(box_points(rng, (-12.0, 0.0, 18.0), 2.0, 60), np.array([0.0, 0.0, 6.0])),
    ]
    frames, _ = run_scene(clusters)
    ids_per_cluster: list[set[int]] = [set() for _ in clusters]
    called, static_total = 0, 0
    for k, (objects, labels, is_mover, truth_pos) in enumerate(frames):
        static_total += int((labels < 0).sum())
        called += int((is_mover & (labels < 0)).sum())
        if k < 2:
            continue  # a track is reported from its third frame of support (min_hits)
        visible = [int((labels == ci).sum()) for ci in range(len(clusters))]
        expected = [ci for ci, n in enumerate(visible) if n >= 20]
        present = sum(n >= 3 for n in visible)
        assert len(expected) <= len(objects) <= present, f"frame {k + 1}: {len(objects)} objects"
        for ci in expected:
            cluster = clusters[ci]
            truth = truth_pos[labels == ci].mean(axis=0)
            best = min(objects, key=lambda o: np.linalg.norm(o.centroid - truth))
            assert np.linalg.norm(best.centroid - truth) < 0.3
            assert np.linalg.norm(best.velocity - cluster.velocity) < 1.0, best.velocity
            assert best.num_points >= 0.9 * visible[ci]
            assert np.all(best.extent[:2] < 2.3) and best.extent[2] < 3.5, best.extent
            ids_per_cluster[ci].add(best.object_id)
    assert all(len(ids) == 1 for ids in ids_per_cluster), ids_per_cluster
    assert len(set.union(*ids_per_cluster)) == len(clusters)
    assert called <= 0.02 * static_total, (called, static_total)


def test_static_scene_has_no_movers() -> None:
    frames, _ = run_scene([], num_frames=10, seed=5)
    assert all(not objects for objects, *_ in frames)
    called = sum(int(m.sum()) for _, _, m, _ in frames)
    total = sum(len(lab) for _, lab, _, _ in frames)
    assert called <= 0.005 * total


def test_track_retired_and_ids_never_reused() -> None:
    rng = np.random.default_rng(1)
    cam = kitti_like_camera()
    detector = MoverDetector(cam, FrontendConfig.kitti())
    box = Cluster(box_points(rng, (0.0, 0.0, 15.0), 2.0, 50), np.array([4.0, 0.0, 0.0]))
    pose = np.eye(4)
    seen_ids: list[int] = []

    def feed(k: int, visible: bool) -> None:
        pw = box.at(k) if visible else np.zeros((0, 3))
        pw_prev = box.at(k - 1) if visible else np.zeros((0, 3))
        upd = detector.detect(k, k * DT, pose, pose, cam.project(pw_prev), cam.project(pw))
        seen_ids.extend(o.object_id for o in upd.objects)

    for k in range(1, 5):
        feed(k, True)
    for k in range(5, 5 + MoverConfig().max_missed + 2):
        feed(k, False)  # the track is retired
    for k in range(20, 24):
        feed(k, True)  # far from the predicted centroid of the old track: a new id
    assert len(set(seen_ids)) == 2 and seen_ids[0] < seen_ids[-1]


def test_rigid_fit_and_ransac_recover_motion() -> None:
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (40, 3)) + [0, 0, 10]
    motion = exp_se3(np.array([0.02, -0.05, 0.01, 0.3, 0.0, -0.2]))
    dst = src @ motion[:3, :3].T + motion[:3, 3]
    np.testing.assert_allclose(fit_rigid(src, dst), motion, atol=1e-9)
    dst_noisy = dst.copy()
    dst_noisy[:10] += rng.uniform(-2, 2, (10, 3))  # a quarter are outliers
    cov_inv = np.tile(np.eye(3) / 0.01**2, (40, 1, 1))
    found, inl = motion_ransac(
        src, dst_noisy, cov_inv, np.ones(40), 16.0, 6, 3.0, 40, np.random.default_rng(0)
    )
    assert found is not None and inl[10:].all() and not inl[:10].any()
    np.testing.assert_allclose(found, motion, atol=1e-6)


def test_cluster_points_splits_far_groups() -> None:
    pts = np.array([[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [5, 0, 0], [5.5, 0, 0.0]])
    labels = cluster_points(pts, 1.0)
    assert labels[0] == labels[1] == labels[2] != labels[3] == labels[4]
    # A larger link (noisier points) joins them.
    assert len(set(cluster_points(pts, 5.0).tolist())) == 1


def test_mover_config_validation() -> None:
    with pytest.raises(ConfigError):
        MoverConfig(min_points=2)
    with pytest.raises(ConfigError):
        MoverConfig(velocity_smoothing=0.0)
    assert FrontendConfig.kitti().movers.enabled and FrontendConfig.kitti_fast().movers.enabled
    assert not FrontendConfig().movers.enabled


def _two_motion_scene(num_static: int, num_mover: int, seed: int = 0):
    """Landmarks (world, as of the last frame) and this frame's stereo measurements: static
    points plus a big box that moved 0.5 m sideways since the last frame."""
    rng = np.random.default_rng(seed)
    cam = kitti_like_camera()
    last, truth = ego_pose(4), ego_pose(5)
    static = np.column_stack(
        [
            rng.uniform(-15, 15, num_static),
            rng.uniform(-3, 1, num_static),
            5 + 40 * rng.random(num_static),
        ]
    )
    static = transform_points(last, static)
    box = transform_points(last, box_points(rng, (1.0, -0.5, 9.0), 4.0, num_mover))
    moved = box + np.array([0.5, 0.0, 0.2])
    pw = np.concatenate([static, box])
    now = np.concatenate([static, moved])
    meas = cam.project(transform_points(invert_se3(truth), now))
    meas += rng.normal(0, 0.3, meas.shape)
    ages = np.concatenate([np.full(num_static, 30.0), np.full(num_mover, 2.0)])
    return cam, last, truth, pw, meas, ages


def test_ego_pose_does_not_follow_a_mover_holding_the_majority() -> None:
    from vslam.frontend.ego_guard import guard_ego
    from vslam.frontend.pose import estimate_pose
    from vslam.geometry.se3 import pose_error

    cam, last, truth, pw, meas, ages = _two_motion_scene(120, 260)
    cfg = FrontendConfig.kitti()
    predicted = last @ invert_se3(ego_pose(3)) @ last  # constant velocity: exact here
    plain = estimate_pose(pw, meas, cam, cfg, prior_world_from_cam=predicted)
    assert plain.success and pose_error(plain.world_from_cam, truth)[0] > 0.3  # locked on
    guarded = guard_ego(plain, pw, meas, cam, cfg, predicted, last, ages)
    assert pose_error(guarded.world_from_cam, truth)[0] < 0.03
    assert guarded.inliers[:120].mean() > 0.9 and not guarded.inliers[120:].any()
    # With the static points in the majority the guard leaves the estimate alone.
    cam, last, truth, pw, meas, ages = _two_motion_scene(300, 80, seed=1)
    plain = estimate_pose(pw, meas, cam, cfg, prior_world_from_cam=predicted)
    again = guard_ego(plain, pw, meas, cam, cfg, predicted, last, ages)
    assert again is plain and pose_error(plain.world_from_cam, truth)[0] < 0.03


def test_a_stopped_object_is_retired_and_takes_no_static_points() -> None:
    rng = np.random.default_rng(2)
    cam = kitti_like_camera()
    detector = MoverDetector(cam, FrontendConfig.kitti())
    box = box_points(rng, (0.0, 0.0, 15.0), 2.0, 50)
    static = np.column_stack(
        [rng.uniform(-10, 10, 300), rng.uniform(-3, 1, 300), 8 + 30 * rng.random(300)]
    )
    pose = np.eye(4)
    ids: list[list[int]] = []
    for k in range(1, 16):
        moving = k < 6  # 4 m/s, then it stops
        prev = box + [0.4 * min(k - 1, 5), 0, 0]
        cur = box + [0.4 * min(k, 5), 0, 0] if moving else prev
        pts_prev, pts_cur = np.concatenate([prev, static]), np.concatenate([cur, static])
        point_ids = np.arange(len(pts_cur))  # the box's points stay its own, as if tracked
        upd = detector.detect(
            k, k * DT, pose, pose, cam.project(pts_prev), cam.project(pts_cur), point_ids
        )
        assert not upd.candidate_is_mover[len(box) :].any(), f"frame {k}: static points taken"
        ids.append([o.object_id for o in upd.objects])
    assert ids[3] and not any(ids[8:]), ids


def test_own_points_tracked_by_the_caller_give_the_same_update(tmp_path: Path) -> None:
    # The tracker KLT-tracks the detector's points in its own call (`own_guess`, `own_flow`);
    # from the same initial guesses that is exactly what the detector tracks on its own.
    config = RenderConfig(num_frames=16, turns=0.1, movers=2, mover_speed=1.5, seed=3)
    seq = open_sequence(write_sequence(config.resized(320, 240), tmp_path / "s"))
    tracker = StereoTracker(seq.camera, FrontendConfig.synthetic())
    checked = 0
    for frame in seq:
        detector = tracker._movers
        assert detector is not None
        prev_img, last = tracker._prev_img, tracker.world_from_cam
        snapshot = copy.deepcopy(detector)
        result = tracker.process(frame)
        if len(snapshot._pts.obj) == 0 or result.status != "tracking" or last is None:
            continue
        assert prev_img is not None
        pose = result.world_from_cam
        a, b = copy.deepcopy(snapshot), copy.deepcopy(snapshot)
        px, guess = a.own_guess(last, pose)
        assert px.shape == guess.shape == (len(snapshot._pts.obj), 2)
        flow = track_features(prev_img, frame.left, px, tracker.config, guess)
        none = np.zeros((0, 3)), np.zeros((0, 2))
        got = a.update(frame, prev_img, last, pose, *none, own_flow=flow)
        want = b.update(frame, prev_img, last, pose, *none)
        assert [(o.object_id, o.num_points) for o in got.objects] == [
            (o.object_id, o.num_points) for o in want.objects
        ]
        for o, p in zip(got.objects, want.objects, strict=True):
            assert np.array_equal(o.points, p.points)
        assert np.array_equal(a._pts.px, b._pts.px)
        checked += 1
    assert checked >= 3


def test_hull_region_drawn_in_a_box_is_the_whole_image_drawing() -> None:
    # The region is drawn and dilated in the box of the points only; it must equal drawing the
    # hulls over the whole image and dilating that, also for hulls at the image border.
    rng = np.random.default_rng(7)
    shape = (120, 200)
    for trial in range(20):
        centres = rng.uniform([0, 0], [200, 120], (3, 2))
        px = np.concatenate([c + rng.normal(0, 8, (10, 2)) for c in centres])
        px = np.clip(px, 0, [199, 119]).astype(np.float32)
        obj = np.repeat(np.arange(3), 10)
        objects = [0, 2] if trial % 2 else [1]
        margin = float(trial % 4) * 2.5
        want = np.zeros(shape, np.uint8)
        for oid in objects:
            hull = cv2.convexHull(np.rint(px[obj == oid]).astype(np.int32))
            cv2.fillConvexPoly(want, hull, 255)
        if margin > 0:
            k = 2 * int(np.ceil(margin)) + 1
            want = cv2.dilate(want, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        got = hull_region(px, obj, objects, shape, margin)
        assert got is not None and np.array_equal(got, want)
        assert np.array_equal(
            pixels_in(got, px),
            want[np.rint(px[:, 1]).astype(int), np.rint(px[:, 0]).astype(int)] > 0,
        )
    assert hull_region(px, obj, [], shape, 3.0) is None
