"""Loop closure in the iSAM2 back end: landmark fusion, the relative-pose loop factor and the
pose-graph route, on a drifted synthetic loop with exact ground truth; the Pose3 graph
optimiser alone on GTSAM's sphere2500."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import pytest

from vslam.backend import BackendConfig, Isam2Backend, batch_optimize
from vslam.backend.pose_graph import PoseEdge, optimize_pose_graph
from vslam.geometry import exp_se3
from vslam.geometry.gtsam_adapter import matrix_from_pose3
from vslam.synthetic import Scene, circle_scene, perturb_poses, trajectory_scene
from vslam.synthetic.revisits import circle_path, split_tracks

NUM_KEYFRAMES = 90
RADIUS = 30.0  # m: about 190 m of path
CUT = 45  # the tracking loss half-way round
# What the dead-reckoned odometry over the tracking loss gets wrong: 0.05 rad of yaw, 0.42 m.
ODOMETRY_ERROR = exp_se3(np.array([0.0, 0.05, 0.0, 0.3, 0.0, 0.3]))
LOOP_SIGMAS = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])


@dataclass(frozen=True)
class DriftedLoop:
    """A car-like camera once round a circle, with a tracking loss half-way that the
    dead-reckoned odometry bridges with a known error, so the second half is off by it.

    Attributes:
        scene: the scene with front-end ids (new ids after gaps, the loss and the revisit).
        loop_pairs: (P, 2) (duplicate_id, kept_id) of the landmarks the end of the loop sees
            again from its start.
    """

    scene: Scene
    loop_pairs: np.ndarray

    @property
    def truth(self) -> np.ndarray:
        return self.scene.world_from_cam


@pytest.fixture(scope="module")
def drifted_loop() -> DriftedLoop:
    poses = circle_path(NUM_KEYFRAMES, RADIUS)
    scene, duplicates = split_tracks(trajectory_scene(poses, pixel_noise=1.0, seed=0), 3, (CUT,))
    first: dict[int, int] = {}
    for k, obs in enumerate(scene.frames):
        for lid in obs.landmark_ids.tolist():
            first.setdefault(lid, k)
    pairs = [(d, o) for d, o in duplicates.items() if first[d] > CUT + 5 and first[o] < CUT]
    return DriftedLoop(scene, np.array(pairs, dtype=np.int64))


def drifted_backend(loop: DriftedLoop, config: BackendConfig | None = None) -> Isam2Backend:
    """The loop fed keyframe by keyframe with front-end guesses (previous estimate times a noisy
    relative motion), the odometry over the tracking loss off by `ODOMETRY_ERROR`."""
    truth = loop.truth
    noisy = perturb_poses(truth, 0.001, 0.02, seed=1)
    backend = Isam2Backend(loop.scene.camera, config or BackendConfig())
    for k, obs in enumerate(loop.scene.frames):
        odometry = None
        guess = truth[0]
        if k > 0:
            rel = np.linalg.inv(truth[k - 1]) @ noisy[k]
            if k == CUT:
                rel = odometry = rel @ ODOMETRY_ERROR
            guess = backend.pose(k - 1) @ rel
        backend.add_keyframe(k, guess, obs.landmark_ids, obs.stereo, odometry=odometry)
        backend.update()
    return backend


def position_errors(backend: Isam2Backend, truth: np.ndarray) -> np.ndarray:
    """(N,) distance (m) of every keyframe from its true position (the gauge is keyframe 0)."""
    est = backend.poses()
    return np.array([np.linalg.norm(est[k][:3, 3] - truth[k][:3, 3]) for k in sorted(est)])


def assert_at_batch_optimum(backend: Isam2Backend, tolerance_m: float) -> None:
    """iSAM2's poses are within `tolerance_m` of batch LM on the same factor graph."""
    batch = batch_optimize(backend.factor_graph(), backend.estimate())
    for k, pose in backend.poses().items():
        ref = matrix_from_pose3(batch.atPose3(gtsam.symbol("x", k)))
        assert np.linalg.norm(pose[:3, 3] - ref[:3, 3]) < tolerance_m, k


def loop_measurement(loop: DriftedLoop) -> np.ndarray:
    """(4, 4) cam_0_from_cam_last, the loop a place recogniser would verify."""
    truth = loop.truth
    return np.linalg.inv(truth[0]) @ truth[-1]


@pytest.fixture(scope="module")
def drifted(drifted_loop: DriftedLoop) -> np.ndarray:
    """The drift before any closure: (N,) position errors (m)."""
    return position_errors(drifted_backend(drifted_loop), drifted_loop.truth)


def test_the_loop_is_drifted_by_the_odometry_error(drifted: np.ndarray) -> None:
    # The second half turned 0.05 rad about the tracking loss, ~40 m from the loop's end.
    assert drifted[CUT - 5] < 0.3
    assert 2.0 < drifted[-1] < 3.5


def test_fused_landmarks_close_the_loop(drifted_loop: DriftedLoop) -> None:
    backend = drifted_backend(drifted_loop)
    pairs = drifted_loop.loop_pairs
    ids_before, _ = backend.landmarks()
    assert np.isin(pairs, ids_before).all()
    assert backend.fuse_landmarks(pairs) == len(pairs)
    report = backend.update()
    assert report.fused_landmarks == len(pairs) and report.closed_loop
    assert report.loop_factors == 0 and not report.refactorized
    assert report.variables_reeliminated > 0
    backend.optimize_more(2)
    errors = position_errors(backend, drifted_loop.truth)
    assert errors[-1] < 0.3 and errors.max() < 0.35
    ids, _ = backend.landmarks()
    assert not np.isin(pairs[:, 0], ids).any()  # the duplicates are gone
    assert np.isin(pairs[:, 1], ids).all()
    assert not backend.landmark_positions(pairs[:, 0])
    assert backend.stats.loops == 1 and backend.stats.fused_landmarks == len(pairs)
    assert_at_batch_optimum(backend, 0.02)
    # A front end that still holds the duplicate ids: they go to the kept landmarks.
    last = drifted_loop.scene.frames[-1]
    assert np.isin(pairs[:, 0], last.landmark_ids).any()
    kept_count = len(ids)
    guess = backend.pose(NUM_KEYFRAMES - 1)
    backend.add_keyframe(NUM_KEYFRAMES, guess, last.landmark_ids, last.stereo)
    assert backend.update().new_landmarks == 0
    ids_after, _ = backend.landmarks()
    assert len(ids_after) == kept_count and not np.isin(pairs[:, 0], ids_after).any()
    assert np.array_equal(backend.canonical_landmark_ids(pairs[:, 0]), pairs[:, 1])


def test_loop_factor_closes_the_loop(drifted_loop: DriftedLoop, drifted: np.ndarray) -> None:
    backend = drifted_backend(drifted_loop)
    a_from_b = loop_measurement(drifted_loop)
    metres, degrees = backend.loop_correction(0, NUM_KEYFRAMES - 1, a_from_b)
    assert metres == pytest.approx(drifted[-1], abs=0.05) and degrees > 2.0
    backend.add_loop(0, NUM_KEYFRAMES - 1, a_from_b, LOOP_SIGMAS)
    report = backend.update()
    assert report.loop_factors == 1 and report.closed_loop and report.fused_landmarks == 0
    backend.optimize_more(2)
    errors = position_errors(backend, drifted_loop.truth)
    assert errors[-1] < 0.05 and errors.max() < 0.35
    assert backend.stats.loops == 1 and backend.stats.loop_factors == 1
    # One hinge (the odometry over the loss) takes the correction; iSAM2's relinearisation
    # thresholds leave it within a few cm of batch there.
    assert_at_batch_optimum(backend, 0.05)


def test_pose_graph_route_closes_a_large_loop(drifted_loop: DriftedLoop) -> None:
    backend = drifted_backend(drifted_loop)
    a_from_b = loop_measurement(drifted_loop)
    last = NUM_KEYFRAMES - 1
    assert backend.loop_needs_pose_graph(0, last, a_from_b)  # 2.7 m, 2.8 degrees
    near = np.linalg.inv(backend.pose(last - 1)) @ backend.pose(last)
    assert not backend.loop_needs_pose_graph(last - 1, last, near)
    report, graph_report = backend.correct_loop_with_pose_graph(0, last, a_from_b, LOOP_SIGMAS)
    assert report.refactorized and report.loop_factors == 1 and report is backend.reports[-1]
    assert graph_report.error_after < 0.05 * graph_report.error_before
    assert graph_report.poses == NUM_KEYFRAMES and graph_report.iterations >= 1
    # Right after the route, before any iSAM2 step: the landmarks moved with their keyframes.
    errors = position_errors(backend, drifted_loop.truth)
    assert errors[-1] < 0.1 and errors.max() < 0.35
    ids, points = backend.landmarks()
    scene_points = drifted_loop.scene.landmarks
    original = ids < len(scene_points)
    point_errors = np.linalg.norm(points[original] - scene_points[ids[original]], axis=1)
    assert np.median(point_errors) < 0.3
    backend.optimize_more(2)
    errors = position_errors(backend, drifted_loop.truth)
    assert errors[-1] < 0.05 and errors.max() < 0.35
    assert backend.stats.refactorizations == 1
    assert_at_batch_optimum(backend, 0.02)
    # iSAM2 goes on incrementally from the corrected point.
    obs = drifted_loop.scene.frames[0]
    backend.add_keyframe(NUM_KEYFRAMES, drifted_loop.truth[0], obs.landmark_ids, obs.stereo)
    assert not backend.update().refactorized


@pytest.fixture(scope="module")
def small_scene() -> Scene:
    return circle_scene(12, 600, seed=3)


def small_backend(scene: Scene, frames: int, config: BackendConfig | None = None) -> Isam2Backend:
    backend = Isam2Backend(scene.camera, config or BackendConfig())
    for k in range(frames):
        obs = scene.frames[k]
        backend.add_keyframe(k, scene.world_from_cam[k], obs.landmark_ids, obs.stereo)
        backend.update()
    return backend


def measuring_keyframes(backend: Isam2Backend, landmark_id: int) -> list[int]:
    """Keyframes with a measurement of the landmark in the solver (one entry per factor)."""
    key = backend.landmark_key(landmark_id)
    out = []
    graph = backend.factor_graph()
    for i in range(graph.size()):
        keys = graph.at(i).keys()
        if len(keys) == 2 and keys[1] == key:
            out.append(gtsam.Symbol(keys[0]).index())
    return sorted(out)


def test_fusion_edge_cases(small_scene: Scene) -> None:
    backend = small_backend(small_scene, 4)
    frames = small_scene.frames
    seen = set(np.concatenate([frames[k].landmark_ids for k in range(4)]).tolist())
    ids4 = frames[4].landmark_ids
    old = [i for i in ids4.tolist() if i in seen and i in set(frames[5].landmark_ids.tolist())]
    a, b = old[:2]
    d = next(i for i in reversed(ids4.tolist()) if i not in seen)  # new at keyframe 4
    dup_a, dup_b, dup_b2, dup_d, new_id, unseen = 10_000, 10_001, 10_002, 10_003, 20_000, 30_000
    # Keyframe 4 measures a twice (also as dup_a), and names b and d only by new ids.
    row = {int(lid): i for i, lid in enumerate(ids4.tolist())}
    renamed = ids4.copy()
    renamed[row[b]], renamed[row[d]] = dup_b, dup_d
    all_ids = np.concatenate([renamed, [dup_a]])
    meas = np.concatenate([frames[4].stereo, frames[4].stereo[[row[a]]]])
    backend.add_keyframe(4, small_scene.world_from_cam[4], all_ids, meas)
    backend.update()
    assert {dup_a, dup_b, dup_d} <= set(backend.landmarks()[0].tolist())
    assert measuring_keyframes(backend, a).count(4) == 1
    pairs = np.array(
        [
            [dup_a, a],  # one keyframe measures both: its measurement of a is kept
            [dup_b, dup_b2],  # a chain: dup_b -> dup_b2 -> b (dup_b2 never seen)
            [dup_b2, b],
            [dup_d, new_id],  # the kept id is not in the graph: it takes over the variable
            [unseen, b],  # a duplicate the back end never saw: an alias only
            [b, dup_b],  # void: they already stand for one landmark
        ]
    )
    assert backend.fuse_landmarks(pairs) == 5
    report = backend.update()
    assert report.fused_landmarks == 3 and report.closed_loop
    ids_after = set(backend.landmarks()[0].tolist())
    assert not {dup_a, dup_b, dup_b2, dup_d, unseen} & ids_after
    assert {a, b, new_id} <= ids_after and d not in ids_after
    assert measuring_keyframes(backend, a).count(4) == 1
    assert measuring_keyframes(backend, b).count(4) == 1  # dup_b's view moved to b
    assert measuring_keyframes(backend, new_id) == [4]
    position = backend.landmark_positions(np.array([new_id]))[new_id]
    assert position == pytest.approx(small_scene.landmarks[d], abs=1e-3)
    canonical = backend.canonical_landmark_ids(np.array([dup_b, dup_b2, unseen, dup_d, 7]))
    assert canonical.tolist() == [b, b, b, new_id, 7]
    # Later sightings by the old ids go to the kept landmarks; one named twice is kept once.
    row5 = {int(lid): i for i, lid in enumerate(frames[5].landmark_ids.tolist())}
    sighted = np.concatenate([frames[5].landmark_ids, [unseen]])
    meas5 = np.concatenate([frames[5].stereo, frames[5].stereo[[row5[b]]]])
    backend.add_keyframe(5, small_scene.world_from_cam[5], sighted, meas5)
    report = backend.update()
    assert report.gated >= 1 and report.new_landmarks == len(set(row5) - ids_after)
    assert measuring_keyframes(backend, b).count(5) == 1
    assert unseen not in set(backend.landmarks()[0].tolist())


def test_bad_fusion_input_is_refused(small_scene: Scene) -> None:
    backend = small_backend(small_scene, 3)
    with pytest.raises(ValueError, match=r"\(P, 2\)"):
        backend.fuse_landmarks(np.array([1, 2, 3]))
    with pytest.raises(ValueError, match="integer"):
        backend.fuse_landmarks(np.array([[1.5, 2.0]]))
    with pytest.raises(ValueError, match=r"\[0, 2\*\*56\)"):
        backend.fuse_landmarks(np.array([[-1, 2]]))
    with pytest.raises(ValueError, match="into itself"):
        backend.fuse_landmarks(np.array([[3, 4], [5, 5]]))
    assert backend.fuse_landmarks(np.zeros((0, 2), dtype=np.int64)) == 0
    assert not backend.has_staged()  # nothing was recorded by the refused calls
    lagged = small_backend(small_scene, 3, BackendConfig(fixed_lag=2))
    with pytest.raises(ValueError, match="fixed-lag mode"):
        lagged.fuse_landmarks(np.array([[1, 2]]))
    with pytest.raises(ValueError, match="fixed-lag mode"):
        lagged.correct_loop_with_pose_graph(0, 2, np.eye(4), LOOP_SIGMAS)


def test_bad_loop_input_is_refused(small_scene: Scene) -> None:
    backend = small_backend(small_scene, 3)
    rel = np.linalg.inv(small_scene.world_from_cam[0]) @ small_scene.world_from_cam[2]
    with pytest.raises(ValueError, match="kf_b=7 is not a keyframe"):
        backend.add_loop(0, 7, rel, LOOP_SIGMAS)
    with pytest.raises(ValueError, match="two keyframes"):
        backend.add_loop(2, 2, rel, LOOP_SIGMAS)
    bad = rel.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        backend.add_loop(0, 2, bad, LOOP_SIGMAS)
    with pytest.raises(ValueError, match="not orthonormal"):
        backend.add_loop(0, 2, rel * 2.0, LOOP_SIGMAS)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        backend.add_loop(0, 2, rel[:3], LOOP_SIGMAS)
    with pytest.raises(ValueError, match="6 sigmas"):
        backend.add_loop(0, 2, rel, LOOP_SIGMAS[:3])
    with pytest.raises(ValueError, match="positive and finite"):
        backend.add_loop(0, 2, rel, -LOOP_SIGMAS)
    assert not backend.has_staged()
    lagged = small_backend(small_scene, 6, BackendConfig(fixed_lag=2))
    with pytest.raises(ValueError, match="left the fixed-lag window"):
        lagged.add_loop(0, 5, rel, LOOP_SIGMAS)
    # Inside the window a loop factor is fine, and a consistent one changes nothing.
    inside = np.linalg.inv(lagged.pose(4)) @ lagged.pose(5)
    lagged.add_loop(4, 5, inside, LOOP_SIGMAS)
    assert lagged.update().loop_factors == 1


def sphere2500_edges(name: str) -> list[PoseEdge]:
    graph, _ = gtsam.readG2o(gtsam.findExampleDataFile(name), True)
    edges = []
    for i in range(graph.size()):
        factor = graph.at(i)
        a, b = factor.keys()
        rel = matrix_from_pose3(factor.measured())
        edges.append(PoseEdge(int(a), int(b), rel, factor.noiseModel().sigmas()))
    return edges


def chained(edges: list[PoseEdge]) -> dict[int, np.ndarray]:
    """world_from_cam of every pose by composing the odometry edges (b = a + 1) from pose 0."""
    poses = {0: np.eye(4)}
    for e in edges:
        if e.b == e.a + 1:
            poses[e.b] = poses[e.a] @ e.a_from_b
    return poses


def test_pose_graph_reaches_the_noise_floor_on_sphere2500() -> None:
    noisy = sphere2500_edges("sphere2500.txt")  # odometry and loop edges, noisy
    truth = chained(sphere2500_edges("sphere2500_groundtruth.txt"))
    initial = chained(noisy)
    assert len(initial) == len(truth) == 2500
    solved, report = optimize_pose_graph(initial, noisy, [0], method="gn")
    _, at_truth = optimize_pose_graph(truth, noisy, [0], max_iterations=0)
    # The optimum fits the measurements at least as well as the true poses do (their error is
    # the noise floor), from a dead-reckoned start thousands of times worse.
    assert report.error_after <= at_truth.error_before
    assert report.error_before > 1000 * at_truth.error_before
    errors_in = [np.linalg.norm(initial[k][:3, 3] - truth[k][:3, 3]) for k in truth]
    errors_out = [np.linalg.norm(solved[k][:3, 3] - truth[k][:3, 3]) for k in truth]
    assert np.mean(errors_out) < 0.25 * np.mean(errors_in)
    assert report.poses == 2500 and report.edges == len(noisy)


def test_bad_pose_graph_input_is_refused() -> None:
    poses = {0: np.eye(4), 1: np.eye(4)}
    edge = PoseEdge(0, 1, np.eye(4), LOOP_SIGMAS)
    with pytest.raises(ValueError, match="at least one fixed"):
        optimize_pose_graph(poses, [edge], [])
    with pytest.raises(ValueError, match="fixed pose 5"):
        optimize_pose_graph(poses, [edge], [5])
    with pytest.raises(ValueError, match=r"edge 0 \(0, 3\)"):
        optimize_pose_graph(poses, [PoseEdge(0, 3, np.eye(4), LOOP_SIGMAS)], [0])
    with pytest.raises(ValueError, match="edge 0 sigmas"):
        optimize_pose_graph(poses, [PoseEdge(0, 1, np.eye(4), np.zeros(6))], [0])
    with pytest.raises(ValueError, match=r"non-finite entries at pose indices \[1\]"):
        optimize_pose_graph({0: np.eye(4), 1: np.full((4, 4), np.nan)}, [edge], [0])
    with pytest.raises(ValueError, match="method"):
        optimize_pose_graph(poses, [edge], [0], method="sgd")  # type: ignore[arg-type]
