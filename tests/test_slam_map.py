"""The persistent map's parts alone: ORB at given keypoints, the map and its covisibility graph,
local-map matching on rendered images with exact geometry, and relabelling fused landmarks."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.frontend import FrontendConfig, StereoTracker
from vslam.frontend.descriptors import OrbDescriber, hamming
from vslam.frontend.features import detect_features
from vslam.frontend.local_map import LocalMapConfig, match_local_map
from vslam.frontend.stereo import match_stereo
from vslam.geometry.se3 import transform_points
from vslam.map import MapKeyframe, SlamMap
from vslam.synthetic.render import RenderConfig, render_stereo_pair, stereo_camera, trajectory


def _keyframe(kf: int, ids: list[int], seed: int = 0) -> MapKeyframe:
    rng = np.random.default_rng(seed + kf)
    n = len(ids)
    meas = np.column_stack(
        [rng.uniform(50, 500, n), rng.uniform(10, 40, n), rng.uniform(50, 400, n)]
    )
    meas[:, 1] = meas[:, 0] - meas[:, 1]
    return MapKeyframe(
        kf,
        0.1 * kf,
        np.eye(4),
        np.asarray(ids, dtype=np.int64),
        meas,
        rng.integers(0, 256, (n, 32), dtype=np.uint8),
    )


def test_orb_describes_every_keypoint_even_at_the_border() -> None:
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (120, 160), dtype=np.uint8)
    px = np.array([[0.0, 0.0], [159.0, 119.0], [80.0, 60.0], [2.0, 100.0]])
    orb = OrbDescriber()
    desc = orb.compute(image, px)
    assert desc.shape == (4, 32) and desc.dtype == np.uint8
    assert (desc.sum(axis=1) > 0).all()
    np.testing.assert_array_equal(orb.compute(image, px), desc)  # deterministic
    other = orb.compute(rng.integers(0, 256, (120, 160), dtype=np.uint8), px)
    assert (hamming(desc, desc) == 0).all()
    assert hamming(desc, other).min() > 60  # unrelated patches: about 128 bits apart


def test_covisibility_counts_shared_landmarks_and_fusion_moves_observations() -> None:
    m = SlamMap()
    m.add_keyframe(_keyframe(0, [0, 1, 2, 3]), {i: np.array([i, 0.0, 5.0]) for i in range(4)})
    m.add_keyframe(_keyframe(1, [2, 3, 4]), {4: np.array([4.0, 0.0, 5.0])})
    m.add_keyframe(_keyframe(2, [3, 4, 5]), {5: np.array([5.0, 0.0, 5.0])})
    cov = m.covisibility
    assert (cov.weight(0, 1), cov.weight(1, 2), cov.weight(0, 2)) == (2, 2, 1)
    assert m.local_keyframes(2, limit=3, min_shared=2) == [2, 1]
    # Two shared landmarks are too few for a local-map neighbour (10 by default): kf 2 alone.
    local = m.local_map(2, exclude=np.array([3]), limit=3)
    assert set(local.ids.tolist()) == {4, 5}
    assert m.landmarks.observers[3] == [0, 1, 2]

    # Landmark 5 (seen by kf 2) is landmark 0 (seen by kf 0) seen again.
    m.fuse(5, 0)
    assert 5 not in m.landmarks and m.landmarks.observers[0] == [0, 2]
    assert 0 in m.keyframes[2].landmark_ids.tolist() and 5 not in m.keyframes[2].landmark_ids
    assert cov.weight(0, 2) == 2
    with pytest.raises(ValueError, match="already in the map"):
        m.add_keyframe(_keyframe(2, [1]))


def test_local_map_matching_refinds_rendered_landmarks_at_their_true_ids() -> None:
    """Landmarks triangulated in frame 0 of a rendered path are found again in frame 6 by
    projection and descriptor, each matched to the corner that images the same 3D point."""
    config = RenderConfig(num_frames=60, turns=0.25, noise_sigma=1.0)
    camera = stereo_camera(config)
    _, poses = trajectory(config)
    fcfg = FrontendConfig.synthetic()
    orb = OrbDescriber()

    def observe(i: int):
        left, right = render_stereo_pair(config, poses[i], i)
        feats = detect_features(left, fcfg)
        sm = match_stereo(left, right, feats.keypoints, fcfg)
        meas = sm.measurements[sm.valid]
        return left, meas, orb.compute(left, meas[:, [0, 2]])

    left0, meas0, desc0 = observe(0)
    world0 = transform_points(poses[0], camera.triangulate(meas0))
    _, meas6, desc6 = observe(6)
    corners, rows = match_local_map(
        poses[6], camera, world0, desc0, meas6, desc6, LocalMapConfig(), max_depth=20.0
    )
    assert len(rows) > 50
    assert len(np.unique(corners)) == len(corners) and len(np.unique(rows)) == len(rows)
    # Every match is the same 3D point: the corner's own triangulation agrees with the landmark.
    found = transform_points(poses[6], camera.triangulate(meas6[corners]))
    err = np.linalg.norm(found - world0[rows], axis=1)
    depth = np.linalg.norm(world0[rows] - poses[6][:3, 3], axis=1)
    assert np.median(err / depth) < 0.02
    assert np.mean(err / depth < 0.05) > 0.95

    # A pose 1 m off projects the landmarks elsewhere: the radius and the stereo check refuse.
    wrong = poses[6].copy()
    wrong[:3, 3] += poses[6][:3, 0] * 1.0
    c_bad, _ = match_local_map(
        wrong, camera, world0, desc0, meas6, desc6, LocalMapConfig(), max_depth=20.0
    )
    assert len(c_bad) < 0.1 * len(rows)


def test_tracker_relabels_fused_landmarks() -> None:
    config = RenderConfig(num_frames=40, turns=0.25)
    camera = stereo_camera(config)
    tracker = StereoTracker(camera, FrontendConfig.synthetic())
    from vslam.frames import StereoFrame

    left, right = render_stereo_pair(config, trajectory(config)[1][0], 0)
    res = tracker.process(StereoFrame(0, 0.0, left, right))
    ids = tracker.landmark_ids
    assert res.status == "initialized" and len(ids) > 20
    a, b = int(ids[0]), int(ids[1])
    # a -> 10**6 (not active: takes the new id); b -> a's old id is gone, so b -> 10**6 drops b.
    tracker.relabel_landmarks(np.array([[a, 10**6], [b, 10**6]]))
    after = tracker.landmark_ids
    assert a not in after and b not in after and 10**6 in after
    assert len(after) == len(ids) - 1 and np.all(np.diff(after) > 0)
