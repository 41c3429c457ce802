"""Landmarks that wait for a second keyframe (`BackendConfig.confirm_keyframes=2`), and the
culling of those no second keyframe sees, in the back end and in the pipeline's map."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from vslam.backend import BackendConfig, Isam2Backend
from vslam.geometry import pose_error
from vslam.io import open_sequence
from vslam.pipeline.pipeline import Pipeline, PipelineConfig
from vslam.synthetic import Scene, circle_scene, perturb_poses

SAMPLE = Path(__file__).resolve().parents[1] / "sample_sequences" / "synthetic_circle"
CONFIRM = BackendConfig(confirm_keyframes=2)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return circle_scene(12, 500, pixel_noise=0.5, seed=11)


def _stereo_factors_of(backend: Isam2Backend, landmark_id: int) -> list[int]:
    """Keyframes of the stereo factors on the landmark's variable in the solver."""
    key = backend.landmark_key(landmark_id)
    graph = backend.factor_graph()
    out = []
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.GenericStereoFactor3D) and f.keys()[1] == key:
            out.append(gtsam.Symbol(f.keys()[0]).index())
    return sorted(out)


def test_a_landmark_seen_once_waits_and_enters_with_its_second_keyframe(scene: Scene) -> None:
    backend = Isam2Backend(scene.camera, CONFIRM)
    f0, f1, f2 = scene.frames[:3]
    backend.add_keyframe(0, scene.world_from_cam[0], f0.landmark_ids, f0.stereo)
    backend.update()
    # The map's first keyframe puts its landmarks in at once.
    assert set(f0.landmark_ids.tolist()) <= backend.lm_book.in_graph
    backend.add_keyframe(1, scene.world_from_cam[1], f1.landmark_ids, f1.stereo)
    backend.update()
    fresh = np.setdiff1d(f1.landmark_ids, f0.landmark_ids)
    assert fresh.size > 20
    waiting = set(fresh.tolist())
    assert not waiting & backend.lm_book.in_graph
    # Meanwhile the back end reports where its keyframe's stereo pair puts each, at that
    # keyframe's estimate: where the graph would hold a landmark seen once.
    positions = backend.landmark_positions(fresh)
    assert set(positions) == waiting
    world_from_cam = backend.pose(1)
    rows = np.isin(f1.landmark_ids, fresh)
    expected = scene.camera.triangulate(f1.stereo[rows]) @ world_from_cam[:3, :3].T
    expected += world_from_cam[:3, 3]
    got = np.array([positions[i] for i in f1.landmark_ids[rows].tolist()])
    np.testing.assert_allclose(got, expected, atol=1e-9)
    backend.add_keyframe(2, scene.world_from_cam[2], f2.landmark_ids, f2.stereo)
    backend.update()
    seen_again = np.intersect1d(fresh, f2.landmark_ids)
    assert seen_again.size > 10
    for lid in seen_again.tolist()[:10]:
        assert lid in backend.lm_book.in_graph
        assert _stereo_factors_of(backend, lid) == [1, 2]  # the first sighting went in too


def test_a_sighting_no_second_keyframe_sees_is_culled(scene: Scene) -> None:
    backend = Isam2Backend(scene.camera, CONFIRM)
    frames = scene.frames
    backend.add_keyframe(0, scene.world_from_cam[0], frames[0].landmark_ids, frames[0].stereo)
    backend.update()
    f1 = frames[1]
    # Landmarks only keyframe 1 will ever see: its sightings under ids no one else uses.
    lone = np.arange(10_000, 10_000 + 15, dtype=np.int64)
    ids = np.concatenate([f1.landmark_ids, lone])
    meas = np.concatenate([f1.stereo, f1.stereo[:15]])
    backend.add_keyframe(1, scene.world_from_cam[1], ids, meas)
    backend.update()
    assert backend.take_culled() == []
    for k in (2, 3):
        backend.add_keyframe(k, scene.world_from_cam[k], frames[k].landmark_ids, frames[k].stereo)
        backend.update()
    # Keyframes 2 and 3 could still have confirmed them; at keyframe 4 they are forgotten.
    assert not set(lone.tolist()) & set(backend.take_culled())
    backend.add_keyframe(4, scene.world_from_cam[4], frames[4].landmark_ids, frames[4].stereo)
    culled = backend.take_culled()
    assert set(lone.tolist()) <= set(culled)
    assert not set(culled) & backend.lm_book.in_graph
    assert backend.landmark_positions(lone) == {}
    assert backend.take_culled() == []  # each culled landmark is reported once


def test_waiting_for_a_second_keyframe_changes_no_pose(scene: Scene) -> None:
    # A landmark seen once carries no information on any pose: leaving it out changes the
    # estimate only by how iSAM2 linearises, while the graph holds fewer landmarks.
    guess = perturb_poses(scene.world_from_cam, 0.01, 0.1, seed=2)
    backends = {}
    for confirm in (1, 2):
        backend = Isam2Backend(scene.camera, BackendConfig(confirm_keyframes=confirm))
        for k, obs in enumerate(scene.frames):
            backend.add_keyframe(k, guess[k], obs.landmark_ids, obs.stereo)
            backend.update()
        backend.optimize_more(3)
        backends[confirm] = backend
    one, two = backends[1].poses(), backends[2].poses()
    assert sorted(one) == sorted(two)
    for k in one:
        dt, dr = pose_error(one[k], two[k])
        assert dt < 2e-3 and dr < 2e-4, f"keyframe {k}: {dt:.4f} m, {dr:.5f} rad apart"
    assert backends[2].num_landmarks < backends[1].num_landmarks


def test_the_pipelines_map_keeps_only_landmarks_two_keyframes_saw() -> None:
    seq = open_sequence(SAMPLE)
    config = PipelineConfig.preset("synthetic")
    config = config.with_(backend=config.backend.with_(confirm_keyframes=2))
    result = Pipeline(seq.camera, config).run(seq)
    slam_map = result.slam_map
    assert slam_map is not None
    # Sightings of the last keyframes may still be confirmed; the map's first keyframe puts
    # its landmarks in at once.
    recent = set(slam_map.keyframe_ids[-(config.backend.confirm_window + 1) :])
    recent.add(slam_map.keyframe_ids[0])
    observers: dict[int, set[int]] = {}
    for kf in slam_map.keyframe_ids:
        for lid in slam_map.keyframes[kf].landmark_ids.tolist():
            observers.setdefault(lid, set()).add(kf)
    once = [lid for lid, kfs in observers.items() if len(kfs) == 1 and lid in slam_map.landmarks]
    assert once and all(observers[lid] <= recent for lid in once)
    gone = [lid for lid, kfs in observers.items() if lid not in slam_map.landmarks]
    assert not gone, "keyframes still observe landmarks the map culled"
    lengths = np.array([len(k) for k in observers.values()])
    assert lengths.mean() > 2.0
