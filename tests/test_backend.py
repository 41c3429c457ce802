"""iSAM2 back end on synthetic circle-of-cameras scenes with exact ground truth."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from vslam.backend import BackendConfig, Isam2Backend, UndeterminedPoseError, batch_optimize
from vslam.eval import ate, umeyama
from vslam.geometry import exp_se3, pose_error
from vslam.geometry.gtsam_adapter import matrix_from_pose3
from vslam.synthetic import Scene, circle_scene, load_kitti_poses, perturb_poses, trajectory_scene

NUM_CAMERAS = 40
NUM_LANDMARKS = 1200


def run(
    scene: Scene,
    config: BackendConfig,
    guess: np.ndarray,
    landmark_guess: np.ndarray | None = None,
    extra: int = 0,
) -> Isam2Backend:
    """Feed every camera of `scene` as a keyframe, updating after each."""
    backend = Isam2Backend(scene.camera, config)
    for k, obs in enumerate(scene.frames):
        if config.mode == "stereo":
            backend.add_keyframe(k, guess[k], obs.landmark_ids, obs.stereo)
        else:
            guesses = (
                {int(i): landmark_guess[i] for i in obs.landmark_ids}
                if landmark_guess is not None
                else None
            )
            backend.add_keyframe(k, guess[k], obs.landmark_ids, obs.mono, landmark_guesses=guesses)
        backend.update()
    if extra:
        backend.optimize_more(extra)
    return backend


def pose_errors(backend: Isam2Backend, scene: Scene) -> np.ndarray:
    """(N, 2) translation (m) and rotation (rad) error of every keyframe."""
    est = backend.poses()
    return np.array([pose_error(est[k], scene.world_from_cam[k]) for k in sorted(est)])


@pytest.fixture(scope="module")
def clean_scene() -> Scene:
    return circle_scene(NUM_CAMERAS, NUM_LANDMARKS, seed=3)


@pytest.fixture(scope="module")
def noisy_scene() -> Scene:
    return circle_scene(NUM_CAMERAS, NUM_LANDMARKS, pixel_noise=1.0, seed=4)


@pytest.fixture(scope="module")
def outlier_scene() -> Scene:
    return circle_scene(NUM_CAMERAS, NUM_LANDMARKS, pixel_noise=1.0, outlier_fraction=0.05, seed=4)


def test_noise_free_stereo_recovers_poses(clean_scene: Scene) -> None:
    guess = perturb_poses(clean_scene.world_from_cam, 0.02, 0.2, seed=1)
    backend = run(clean_scene, BackendConfig(relinearize_threshold=1e-5), guess, extra=5)
    errors = pose_errors(backend, clean_scene)
    assert len(errors) == NUM_CAMERAS
    assert errors[:, 0].max() < 1e-6
    assert errors[:, 1].max() < 1e-6
    ids, points = backend.landmarks()
    np.testing.assert_allclose(points, clean_scene.landmarks[ids], atol=1e-6)


def test_noise_free_monocular_recovers_poses(clean_scene: Scene) -> None:
    # The first two poses are exact: the first fixes the gauge, their distance the scale.
    guess = perturb_poses(clean_scene.world_from_cam, 0.01, 0.05, seed=2, keep_first=2)
    rng = np.random.default_rng(5)
    landmark_guess = clean_scene.landmarks + rng.normal(0, 0.05, clean_scene.landmarks.shape)
    config = BackendConfig(
        mode="mono", relinearize_threshold=1e-5, mono_min_views=2, mono_min_parallax_deg=1.0
    )
    backend = run(clean_scene, config, guess, landmark_guess, extra=8)
    errors = pose_errors(backend, clean_scene)
    assert len(errors) == NUM_CAMERAS
    assert errors[:, 0].max() < 1e-6
    assert errors[:, 1].max() < 1e-6


def test_monocular_triangulates_without_landmark_guesses(clean_scene: Scene) -> None:
    guess = perturb_poses(clean_scene.world_from_cam, 0.002, 0.01, seed=2, keep_first=2)
    config = BackendConfig(
        mode="mono", relinearize_threshold=1e-5, mono_min_views=2, mono_min_parallax_deg=1.0
    )
    backend = run(clean_scene, config, guess, extra=8)
    errors = pose_errors(backend, clean_scene)
    assert errors[:, 0].max() < 1e-5
    assert backend.num_landmarks > 0.8 * NUM_LANDMARKS * 0.6


@pytest.mark.parametrize("mode", ["stereo", "mono"])
def test_pose_guess_is_refined_against_the_solved_landmarks(clean_scene: Scene, mode: str) -> None:
    # Exact poses for the first keyframes; the last one comes with a guess 0.3 m and about 3
    # degrees off. The solver's first linearisation point of a new pose is its initial value.
    truth = clean_scene.world_from_cam
    k = 6
    bad = truth[k] @ exp_se3(np.array([0.03, -0.04, 0.02, 0.2, -0.1, 0.2]))
    assert pose_error(bad, truth[k])[0] > 0.25
    for refine, tolerance in ((True, 1e-6), (False, None)):
        config = BackendConfig(
            mode=mode, mono_min_views=2, mono_min_parallax_deg=1.0, refine_pose_guess=refine
        )
        backend = Isam2Backend(clean_scene.camera, config)
        for j in range(k + 1):
            obs = clean_scene.frames[j]
            meas = obs.stereo if mode == "stereo" else obs.mono
            guesses = {int(i): clean_scene.landmarks[i] for i in obs.landmark_ids}
            guess = bad if j == k else truth[j]
            backend.add_keyframe(j, guess, obs.landmark_ids, meas, landmark_guesses=guesses)
            backend.update()
        start = matrix_from_pose3(backend.linearization_point().atPose3(X(k)))
        if tolerance is not None:
            assert pose_error(start, truth[k])[0] < tolerance
            assert pose_error(start, truth[k])[1] < tolerance
        else:
            np.testing.assert_allclose(start, bad, atol=1e-12)


def test_monocular_landmark_starts_where_the_map_puts_it(clean_scene: Scene) -> None:
    # A front end's own map can be at another scale: landmark guesses 1.5x too far from the
    # world origin. New landmarks should start at their triangulation from the current poses.
    truth = clean_scene.world_from_cam
    config = BackendConfig(mode="mono", mono_min_views=2, mono_min_parallax_deg=1.0)
    backend = Isam2Backend(clean_scene.camera, config)
    for j in range(4):
        obs = clean_scene.frames[j]
        guesses = {int(i): 1.5 * clean_scene.landmarks[i] for i in obs.landmark_ids}
        backend.add_keyframe(j, truth[j], obs.landmark_ids, obs.mono, landmark_guesses=guesses)
        backend.update()
    ids, _ = backend.landmarks()
    assert len(ids) > 100
    lin = backend.linearization_point()
    start = np.array([lin.atPoint3(backend.landmark_key(int(i))) for i in ids])
    np.testing.assert_allclose(start, clean_scene.landmarks[ids], atol=1e-6)


def test_noisy_stereo_accuracy(noisy_scene: Scene) -> None:
    guess = perturb_poses(noisy_scene.world_from_cam, 0.02, 0.2, seed=1)
    backend = run(noisy_scene, BackendConfig(), guess, extra=3)
    errors = pose_errors(backend, noisy_scene)
    # 1 px noise, 0.5 m baseline, points 7-13 m away, ~400 per view: a few centimetres.
    assert errors[:, 0].mean() < 0.05
    assert np.degrees(errors[:, 1]).mean() < 0.2


def test_outliers_do_not_pull_the_solution(noisy_scene: Scene, outlier_scene: Scene) -> None:
    guess = perturb_poses(noisy_scene.world_from_cam, 0.02, 0.2, seed=1)
    clean = run(noisy_scene, BackendConfig(), guess, extra=3).poses()
    robust = run(outlier_scene, BackendConfig(), guess, extra=3).poses()
    no_defence = BackendConfig(
        robust="none", outlier_chi2_stereo=None, outlier_chi2_mono=None, max_init_reprojection=1e9
    )
    plain = run(outlier_scene, no_defence, guess, extra=3).poses()

    def mean_diff(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> float:
        return float(np.mean([pose_error(a[k], b[k])[0] for k in a]))

    truth = {k: p for k, p in enumerate(noisy_scene.world_from_cam)}
    robust_shift = mean_diff(robust, clean)
    plain_shift = mean_diff(plain, clean)
    clean_error = mean_diff(clean, truth)
    # 5 % gross outliers cost at most 25 % of accuracy and move the solution by less than its own
    # noise-induced error (measured: shift 0.95 cm, error 1.85 cm clean, 2.17 cm with outliers)...
    assert robust_shift < 0.6 * clean_error
    assert mean_diff(robust, truth) < 1.25 * clean_error
    # ...while without the kernel and the chi-square culling they pull it far away.
    assert plain_shift > 5 * robust_shift


def test_isam2_equals_batch_levenberg_marquardt(noisy_scene: Scene) -> None:
    # iSAM2 is exact up to its relinearisation threshold; with a small one it matches batch LM.
    # The partial relinearisation check (a default for speed) does not visit a subtree whose
    # parent clique did not move, so a landmark with three views can lag by ~1.5e-4 m there;
    # the exactness claim is for the full check.
    guess = perturb_poses(noisy_scene.world_from_cam, 0.02, 0.2, seed=1)
    config = BackendConfig(relinearize_threshold=1e-5, partial_relinearization_check=False)
    backend = run(noisy_scene, config, guess, extra=10)
    solution = batch_optimize(backend.factor_graph(), backend.linearization_point())
    est = backend.estimate()
    worst = 0.0
    for key in solution.keys():
        sym = gtsam.Symbol(key)
        if sym.chr() == ord("x"):
            a = matrix_from_pose3(solution.atPose3(key))
            b = matrix_from_pose3(est.atPose3(key))
            worst = max(worst, np.abs(a - b).max())
        else:
            worst = max(worst, np.abs(solution.atPoint3(key) - est.atPoint3(key)).max())
    assert worst < 1e-4


def test_update_reports_what_isam2_did(noisy_scene: Scene) -> None:
    backend = Isam2Backend(noisy_scene.camera, BackendConfig(evaluate_error=True))
    guess = perturb_poses(noisy_scene.world_from_cam, 0.02, 0.2, seed=1)
    for k in range(5):
        obs = noisy_scene.frames[k]
        backend.add_keyframe(k, guess[k], obs.landmark_ids, obs.stereo)
        report = backend.update()
        assert report.keyframe_ids == (k,)
        assert report.new_factors >= len(obs.landmark_ids) * 0.9
        assert report.variables_reeliminated > 0
        assert report.cliques > 0
        assert report.error_after is not None and report.error_before is not None
        assert report.error_after <= report.error_before + 1e-9
        assert not report.recovered
    assert len(backend.reports) == 5


def test_marginal_covariance(noisy_scene: Scene) -> None:
    guess = perturb_poses(noisy_scene.world_from_cam, 0.02, 0.2, seed=1)
    backend = run(noisy_scene, BackendConfig(), guess)
    first = backend.marginal_covariance(0)
    later = backend.marginal_covariance(NUM_CAMERAS // 2)
    for cov in (first, later):
        assert cov.shape == (6, 6)
        np.testing.assert_allclose(cov, cov.T, atol=1e-12)
        assert np.linalg.eigvalsh(cov).min() > 0
    # The gauge prior pins the first pose; the farthest pose is the least certain.
    assert np.trace(first) < 1e-9
    assert np.trace(later) > 100 * np.trace(first)
    with pytest.raises(KeyError):
        backend.marginal_covariance(10_000)


def test_degenerate_stereo_input_does_not_raise(clean_scene: Scene) -> None:
    backend = Isam2Backend(clean_scene.camera, BackendConfig())
    obs0 = clean_scene.frames[0]
    # A disparity that would put the point at the camera centre (depth 2e-7 m) is gated out.
    backend.add_keyframe(
        0,
        clean_scene.world_from_cam[0],
        np.append(obs0.landmark_ids, 90_000),
        np.vstack([obs0.stereo, [1e9, -1e9, 200.0]]),
    )
    assert backend.update().gated == 1
    assert 90_000 not in backend.landmarks()[0]
    bad = np.array(
        [
            [300.0, 300.0, 200.0],  # zero disparity
            [300.0, 310.0, 200.0],  # negative disparity
            [300.0, 299.9, 200.0],  # tiny disparity
            [np.nan, 290.0, 200.0],  # NaN
            [np.inf, 290.0, 200.0],  # inf
        ]
    )
    ids = np.array([90_001, 90_002, 90_003, 90_004, 90_005])
    obs1 = clean_scene.frames[1]
    # A guess turned around puts the known landmarks behind the camera; refined from the
    # previous keyframe's pose, where they fit, it is recovered, and only the bad ones go.
    turned = clean_scene.world_from_cam[1].copy()
    turned[:3, :3] = turned[:3, :3] @ np.diag([-1.0, 1.0, -1.0])
    backend.add_keyframe(
        1,
        turned,
        np.concatenate([ids, obs1.landmark_ids]),
        np.concatenate([bad, obs1.stereo]),
    )
    report = backend.update()
    assert len(ids) <= report.gated < len(ids) + 0.1 * len(obs1.landmark_ids)
    t_err, r_err = pose_error(backend.pose(1), clean_scene.world_from_cam[1])
    assert t_err < 0.05 and r_err < 0.01
    # A keyframe with no measurements at all, a duplicate id and a NaN pose guess.
    backend.add_keyframe(2, np.full((4, 4), np.nan), np.array([5, 5]), np.zeros((2, 3)))
    backend.update()
    backend.add_keyframe(3, clean_scene.world_from_cam[3])
    backend.update()
    assert backend.keyframe_ids == [0, 1, 2, 3]
    assert all(np.isfinite(p).all() for p in backend.poses().values())


def test_wrongly_shaped_measurements_are_refused_before_anything_is_staged(
    clean_scene: Scene,
) -> None:
    backend = Isam2Backend(clean_scene.camera, BackendConfig())
    obs = clean_scene.frames[0]
    pose = clean_scene.world_from_cam[0]
    with pytest.raises(ValueError, match=r"stereo measurements must be \(K, 3\)"):
        backend.add_keyframe(0, pose, obs.landmark_ids, obs.mono)
    with pytest.raises(ValueError, match=r"mono_uv must be \(J, 2\)"):
        backend.add_keyframe(0, pose, mono_ids=obs.landmark_ids, mono_uv=obs.stereo)
    with pytest.raises(ValueError, match="odometry has non-finite entries"):
        backend.add_keyframe(
            0, pose, obs.landmark_ids, obs.stereo, odometry=np.full((4, 4), np.nan)
        )
    with pytest.raises(ValueError, match=r"landmark_guesses\[7\] must be a 3-vector"):
        backend.add_keyframe(0, pose, obs.landmark_ids, obs.stereo, landmark_guesses={7: [1, 2]})
    # A guess that contradicts its stereo measurement (1 km off) gives way to triangulation; a
    # NaN guess counts as none.
    lid, other = int(obs.landmark_ids[0]), int(obs.landmark_ids[1])
    far = clean_scene.landmarks[lid] + 1000.0
    guesses = {lid: far, other: np.full(3, np.nan)}
    backend.add_keyframe(0, pose, obs.landmark_ids, obs.stereo, landmark_guesses=guesses)
    backend.update()
    assert backend.keyframe_ids == [0]  # the refused calls left nothing behind
    ids, points = backend.landmarks()
    for i in (lid, other):
        assert np.linalg.norm(points[ids == i][0] - clean_scene.landmarks[i]) < 1e-3


def test_degenerate_monocular_input_does_not_raise(clean_scene: Scene) -> None:
    backend = Isam2Backend(clean_scene.camera.left, BackendConfig(mode="mono"))
    for k in range(4):
        obs = clean_scene.frames[k]
        uv = obs.mono.copy()
        uv[:5] = np.nan
        if k == 2:
            uv[5:] = uv[5:] + 400.0  # garbage far from any prediction
        # Landmarks seen once only (k-specific ids) must stay out of the graph.
        once = np.array([100_000 + k])
        backend.add_keyframe(
            k,
            clean_scene.world_from_cam[k],
            np.concatenate([obs.landmark_ids, once]),
            np.concatenate([uv, [[320.0, 240.0]]]),
        )
        backend.update()
    ids, _ = backend.landmarks()
    assert not set(ids.tolist()) & {100_000, 100_001, 100_002, 100_003}
    assert backend.num_keyframes == 4


def _outlier_factors_on_pose(backend: Isam2Backend, kf: int, outliers: np.ndarray) -> int:
    """How many stereo factors of keyframe `kf` in the solver carry one of `outliers` (K, 3)."""
    count = 0
    graph = backend.factor_graph()
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.GenericStereoFactor3D) and f.keys()[0] == X(kf):
            z = f.measured()
            if np.isclose(outliers, [z.uL(), z.uR(), z.v()]).all(axis=1).any():
                count += 1
    return count


def test_outlier_test_waits_for_the_estimate_to_settle(outlier_scene: Scene) -> None:
    # A stereo measurement is tested `outlier_check_delay_stereo` solves after it arrives and
    # removed at the update after that: keyframe 0's gross outliers stay through update `delay`
    # and go at the next one (as long as their landmarks keep another stereo measurement).
    delay = 3
    backend = Isam2Backend(outlier_scene.camera, BackendConfig(outlier_check_delay_stereo=delay))
    guess = perturb_poses(outlier_scene.world_from_cam, 0.02, 0.2, seed=1)
    frame0 = outlier_scene.frames[0]
    outliers = frame0.stereo[frame0.is_outlier]
    assert len(outliers) >= 5
    counts = []
    for k in range(delay + 2):
        obs = outlier_scene.frames[k]
        backend.add_keyframe(k, guess[k], obs.landmark_ids, obs.stereo)
        backend.update()
        counts.append(_outlier_factors_on_pose(backend, 0, outliers))
    in_graph = counts[0]
    assert in_graph >= 0.8 * len(outliers)  # the 50 px init gate lets most gross ones in
    assert counts[:-1] == [in_graph] * (delay + 1)
    # Not all go: an outlier that created its landmark is its only measurement (the good views
    # that followed fail the init gate against its wrong position), so it stays.
    assert counts[-1] < in_graph


def test_monocular_landmark_that_cannot_spare_a_view_is_dropped(clean_scene: Scene) -> None:
    # A two-view monocular landmark with one view 30 px off across the epipolar line (rows;
    # the cameras move sideways), which no depth can explain: the robust solve splits the
    # error, both views fail the chi-square test, and removing either would leave its depth
    # free. The landmark is dropped whole instead, and comes back from later, good views.
    frames = clean_scene.frames
    common = set(frames[0].landmark_ids.tolist())
    for k in range(1, 6):
        common &= set(frames[k].landmark_ids.tolist())
    lid = min(common)
    config = BackendConfig(
        mode="mono", mono_min_views=2, mono_min_parallax_deg=1.0, outlier_check_delay_mono=1
    )
    backend = Isam2Backend(clean_scene.camera.left, config)
    truth = clean_scene.landmarks
    for k in range(8):
        obs = frames[k]
        uv = obs.mono.copy()
        if k == 1:
            uv[obs.landmark_ids == lid, 1] += 30.0
        if k in (1, 2):
            # Views 0 and 1 make the landmark; view 2 is withheld so it has only two.
            keep = obs.landmark_ids != lid if k == 2 else np.ones(len(uv), dtype=bool)
        else:
            keep = np.ones(len(uv), dtype=bool)
        guesses = {int(i): truth[i] for i in obs.landmark_ids[keep]}
        backend.add_keyframe(
            k,
            clean_scene.world_from_cam[k],
            obs.landmark_ids[keep],
            uv[keep],
            landmark_guesses=guesses,
        )
        assert not backend.update().recovered
    assert backend.dropped_landmarks >= 1
    ids, points = backend.landmarks()
    assert lid in ids.tolist()  # re-made from views 3 on
    np.testing.assert_allclose(points[ids.tolist().index(lid)], truth[lid], atol=1e-3)


@pytest.mark.parametrize("factorization", ["cholesky", "qr"])
def test_indeterminate_system_is_recovered_without_losing_the_map(
    clean_scene: Scene, factorization: str
) -> None:
    # mono_min_views=1 lets single-view landmarks in: GTSAM throws IndeterminantLinearSystem.
    # With QR it can also surface only at back-substitution (seen on the real BA, every second
    # frame with relinearize_skip 5), which update() therefore runs itself.
    config = BackendConfig(
        mode="mono", mono_min_views=1, mono_min_parallax_deg=0.0, factorization=factorization
    )
    backend = Isam2Backend(clean_scene.camera.left, config)
    assert backend.uses_qr == (factorization == "qr")
    landmark_guess = {i: clean_scene.landmarks[i] for i in range(len(clean_scene.landmarks))}
    obs0 = clean_scene.frames[0]
    backend.add_keyframe(
        0,
        clean_scene.world_from_cam[0],
        obs0.landmark_ids,
        obs0.mono,
        landmark_guesses=landmark_guess,
    )
    report = backend.update()
    assert report.recovered
    assert backend.uses_qr  # a monocular Cholesky solver that needed a rebuild switches to QR
    obs1 = clean_scene.frames[1]
    backend.add_keyframe(
        1,
        clean_scene.world_from_cam[1],
        obs1.landmark_ids,
        obs1.mono,
        landmark_guesses=landmark_guess,
    )
    backend.update()
    assert backend.keyframe_ids == [0, 1]
    assert all(np.isfinite(p).all() for p in backend.poses().values())


def test_fixed_lag_window_bounds_the_problem(kitti00_gt) -> None:
    poses = load_kitti_poses(str(kitti00_gt / "KITTI_00_gt.txt"))[:600:3]
    scene = trajectory_scene(poses, pixel_noise=0.5, seed=7)
    guess = perturb_poses(scene.world_from_cam, 0.002, 0.02, seed=1)
    lag = 10
    backend = Isam2Backend(scene.camera, BackendConfig(fixed_lag=lag))
    sizes = []
    for k, obs in enumerate(scene.frames):
        # The front end would give a guess chained from the previous estimate.
        if k > 0:
            prev_true = scene.world_from_cam[k - 1]
            rel = np.linalg.inv(prev_true) @ guess[k]
            g = backend.pose(k - 1) @ rel
        else:
            g = guess[0]
        backend.add_keyframe(k, g, obs.landmark_ids, obs.stereo)
        report = backend.update()
        sizes.append(backend.estimate().size())
        assert not report.recovered
    assert backend.num_keyframes == len(scene.frames)
    # The number of variables in the solver stops growing once the window is full.
    assert max(sizes[-50:]) < 1.5 * np.mean(sizes[lag + 5 : lag + 25])
    est = backend.poses()
    traj = np.array([est[k] for k in range(len(scene.frames))])
    result = ate(traj, scene.world_from_cam)
    assert result.rmse < 1.0  # ~400 m of path with 0.5 px noise, no loop closure


def test_fixed_lag_window_counts_keyframes_not_seconds(clean_scene: Scene) -> None:
    backend = Isam2Backend(clean_scene.camera, BackendConfig(fixed_lag=3))
    for k in range(8):
        obs = clean_scene.frames[k]
        pose = clean_scene.world_from_cam[k]
        backend.add_keyframe(k, pose, obs.landmark_ids, obs.stereo, timestamp=0.1 * k)
        backend.update()
    inside = []
    for k in range(8):
        try:
            backend.marginal_covariance(k)
            inside.append(k)
        except KeyError:
            pass
    assert inside == [4, 5, 6, 7]  # 0.7 s of frames, but only the last 3 + 1 keyframes
    with pytest.raises(ValueError, match="not before the previous"):
        backend.add_keyframe(8, clean_scene.world_from_cam[8], timestamp=0.5)
    with pytest.raises(ValueError, match="finite"):
        backend.add_keyframe(8, clean_scene.world_from_cam[8], timestamp=float("nan"))
    backend.add_keyframe(8, clean_scene.world_from_cam[8], timestamp=0.8)  # nothing was staged


def test_monocular_skip_still_relinearises_the_new_variables(clean_scene: Scene) -> None:
    # With relinearize_skip 5, updates 1-4 relinearise nothing in iSAM2; in monocular mode the
    # variables added in the last 5 updates are relinearised anyway (their start is poor).
    guess = perturb_poses(clean_scene.world_from_cam, 0.02, 0.2, seed=2, keep_first=2)
    for mode, relinearised in (("mono", True), ("stereo", False)):
        config = BackendConfig(
            mode=mode, relinearize_skip=5, mono_min_views=2, refine_pose_guess=False
        )
        backend = Isam2Backend(clean_scene.camera, config)
        starts: dict[int, gtsam.Pose3] = {}
        for k in range(4):
            obs = clean_scene.frames[k]
            meas = obs.stereo if mode == "stereo" else obs.mono
            backend.add_keyframe(k, guess[k], obs.landmark_ids, meas)
            backend.update()
            starts.setdefault(k, backend.linearization_point().atPose3(X(k)))
        lin = backend.linearization_point()
        moved = [not lin.atPose3(X(k)).equals(starts[k], 1e-12) for k in range(1, 4)]
        assert any(moved) == relinearised, mode


def test_monocular_fixed_lag_skip_is_warned_about(caplog: pytest.LogCaptureFixture) -> None:
    camera = circle_scene(4, 50, seed=1).camera.left
    with caplog.at_level("WARNING", logger="vslam.backend.isam2"):
        Isam2Backend(camera, BackendConfig(mode="mono", relinearize_skip=5))
        Isam2Backend(camera, BackendConfig(mode="mono", fixed_lag=10))
        assert not caplog.records
        Isam2Backend(camera, BackendConfig(mode="mono", relinearize_skip=5, fixed_lag=10))
    assert "relinearize_skip=5 is ignored in monocular fixed-lag mode" in caplog.text


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="mode"):
        BackendConfig(mode="lidar")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fixed_lag"):
        BackendConfig(fixed_lag=1)
    with pytest.raises(ValueError, match="preset"):
        BackendConfig.preset("nope")
    assert BackendConfig.preset("kitti").mode == "stereo"
    with pytest.raises(ValueError, match="StereoCamera"):
        Isam2Backend(circle_scene(3, 20).camera.left, BackendConfig())
    with pytest.raises(ValueError, match="thresholds"):
        BackendConfig(relinearize_rotation=0.0)
    with pytest.raises(ValueError, match="thresholds"):
        BackendConfig(relinearize_threshold=-1.0)


def test_relinearisation_thresholds_are_per_variable_type(noisy_scene: Scene) -> None:
    # A variable's linearisation point moves only when iSAM2 relinearises it.
    guess = perturb_poses(noisy_scene.world_from_cam, 0.02, 0.2, seed=1)
    never = dict(relinearize_rotation=1e9, relinearize_translation=1e9, relinearize_landmark=1e9)
    never["refine_pose_guess"] = False  # new poses start at exactly the guess

    def linearised_points(backend: Isam2Backend) -> dict[int, np.ndarray]:
        """Landmark id -> its position at the linearisation point, for the landmarks still on
        their first variable (a re-created one starts from another triangulation)."""
        lin = backend.linearization_point()
        ids, _ = backend.landmarks()
        first = [lid for lid in ids.tolist() if backend.lm_book.keys.generation(lid) == 0]
        keys = {lid: backend.landmark_key(lid) for lid in first}
        return {lid: np.asarray(lin.atPoint3(key)) for lid, key in keys.items() if lin.exists(key)}

    def moved(config: BackendConfig) -> tuple[int, int]:
        backend = run(noisy_scene, config, guess)
        lin = backend.linearization_point()
        poses = sum(
            not np.allclose(matrix_from_pose3(lin.atPose3(X(k))), guess[k], atol=1e-12)
            for k in range(len(guess))
        )
        points = linearised_points(backend)
        # (The outlier test may drop a different lone landmark in each run: compare the rest.)
        return poses, sum(
            not np.allclose(p, start[lid], atol=1e-12) for lid, p in points.items() if lid in start
        )

    start = linearised_points(run(noisy_scene, BackendConfig(**never), guess))
    assert moved(BackendConfig(**never)) == (0, 0)
    poses, points = moved(BackendConfig(**{**never, "relinearize_landmark": 1e-6}))
    assert poses == 0 and points > len(start) // 2
    poses, points = moved(BackendConfig(**{**never, "relinearize_translation": 1e-6}))
    # All but the gauge-fixed first pose and the newest (checked at the next update only).
    assert poses >= len(guess) - 2 and points == 0


def test_pose_graph_keys_are_world_from_cam(clean_scene: Scene) -> None:
    backend = run(clean_scene, BackendConfig(), clean_scene.world_from_cam)
    pose = matrix_from_pose3(backend.estimate().atPose3(X(5)))
    np.testing.assert_allclose(pose, clean_scene.world_from_cam[5], atol=1e-6)


@pytest.mark.parametrize(
    "changes", [{"factorization": "qr"}, {"optimizer": "dogleg"}, {"relinearize_skip": 5}]
)
def test_solver_variants_agree(changes: dict) -> None:
    scene = circle_scene(12, 400, pixel_noise=1.0, seed=4)
    guess = perturb_poses(scene.world_from_cam, 0.02, 0.2, seed=1)
    # Culling off, a tight relinearisation threshold and 8 extra iterations: every variant solves
    # the same graph to convergence (with the default 0.01 threshold iSAM2 stops millimetres from
    # the optimum; after 5 iterations skipping relinearisation was still 1e-4 m away).
    base = BackendConfig(
        outlier_chi2_stereo=None, outlier_chi2_mono=None, relinearize_threshold=1e-5
    )
    reference = run(scene, base, guess, extra=8).poses()
    variant = run(scene, base.with_(**changes), guess, extra=8).poses()
    worst = max(pose_error(variant[k], reference[k])[0] for k in reference)
    assert worst < 1e-4


def _fuzz_start(
    rng: np.random.Generator, seed: int, *extra: tuple[str, float, Callable[[], object]]
) -> tuple[Scene, BackendConfig, np.ndarray, Isam2Backend]:
    """The fuzzers' common start: a 16-camera circle, a configuration drawn from `rng` (stereo
    or mono; fixed lag, QR, relinearize_skip, another kernel, pose refinement, then each of
    `extra`, every one with its probability), perturbed pose guesses and the back end."""
    scene = circle_scene(16, 400, pixel_noise=1.0, seed=5)
    mode = str(rng.choice(["stereo", "mono"]))
    changes: dict = {"mode": mode}
    for name, p, value in (
        ("fixed_lag", 0.3, lambda: int(rng.integers(3, 8))),
        ("factorization", 0.3, lambda: "qr"),
        ("relinearize_skip", 0.3, lambda: int(rng.integers(2, 6))),
        ("robust", 0.2, lambda: str(rng.choice(["cauchy", "tukey", "none"]))),
        ("refine_pose_guess", 0.2, lambda: bool(rng.random() < 0.5)),
        *extra,
    ):
        if rng.random() < p:
            changes[name] = value()
    config = BackendConfig(**changes)
    camera = scene.camera if mode == "stereo" else scene.camera.left
    guess = perturb_poses(
        scene.world_from_cam, float(rng.uniform(0, 0.2)), float(rng.uniform(0, 1.0)), seed=seed
    )
    return scene, config, guess, Isam2Backend(camera, config)


@dataclass
class FuzzRun:
    """A fuzzed run: the back end, its configuration, the scene, each keyframe's frame in it,
    and the keyframes that got neither corrupted measurements nor a corrupted guess."""

    backend: Isam2Backend
    config: BackendConfig
    scene: Scene
    frame_of: dict[int, int]
    clean: set[int]


def _hostile_run(seed: int) -> FuzzRun:
    """Feed a 16-camera scene with seeded hostile input: garbage, NaN, infinite and duplicated
    measurements, foreign ids, NaN, flipped, far-off and repeated pose guesses, empty
    keyframes, skipped updates and extra iterations, in a seeded configuration."""
    rng = np.random.default_rng(seed)
    scene, config, guess, backend = _fuzz_start(rng, seed)
    frame_of: dict[int, int] = {}
    clean: set[int] = set()
    mode = config.mode
    order = list(range(len(scene.frames)))
    if rng.random() < 0.3:
        order = order[::2]
    for step, k in enumerate(order):
        obs = scene.frames[k]
        meas = (obs.stereo if mode == "stereo" else obs.mono).copy()
        ids = obs.landmark_ids.copy()
        corrupt = rng.random() < 0.5 and step > 0
        if corrupt:
            for kind in rng.choice(8, size=rng.integers(1, 4), replace=False):
                sel = rng.random(len(ids)) < rng.uniform(0.0, 0.6)
                shape = (int(sel.sum()), meas.shape[1])
                if kind == 0:
                    meas[sel] = np.nan
                elif kind == 1:
                    meas[sel] = np.inf * rng.choice([-1, 1], size=shape)
                elif kind == 2:
                    meas[sel] = rng.uniform(-1e9, 1e9, size=shape)
                elif kind == 3 and mode == "stereo":  # negative disparity
                    meas[sel, 1] = meas[sel, 0] + rng.uniform(0, 50, sel.sum())
                elif kind == 4:
                    meas[sel] += rng.normal(0, 300, size=shape)
                elif kind == 5:
                    ids[sel] = rng.choice(ids, size=sel.sum())  # duplicates
                elif kind == 6:
                    ids[sel] = rng.integers(10**6, 10**6 + 50, size=sel.sum())  # foreign ids
                elif kind == 7 and mode == "stereo":  # vanishing disparity
                    meas[sel, 1] = meas[sel, 0] - 1e-9
        g = guess[k].copy()
        r = rng.random()
        if r < 0.05 and step:
            g = np.full((4, 4), np.nan)
        elif r < 0.1:
            g[:3, :3] = g[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # facing backwards
        elif r < 0.15:
            g = guess[order[step - 1]] if step else g
        elif r < 0.2:
            g[:3, 3] += rng.normal(0, 50, 3)
        if rng.random() < 0.05:
            ids, meas = ids[:0], meas[:0]
            corrupt = True
        backend.add_keyframe(step, g, ids, meas)
        frame_of[step] = k
        if not corrupt and r >= 0.2:
            clean.add(step)
        if rng.random() < 0.8 or step == len(order) - 1:
            backend.update()
        if rng.random() < 0.05:
            backend.optimize_more(2)
    return FuzzRun(backend, config, scene, frame_of, clean)


# Seeds 2 and 3 are controls. The others broke the back end before its fixes: keyframes cut loose
# from the map by the outlier test (QR then put landmarks 1e15 m away, Cholesky could not be
# recovered: 1, 30, 34), also when they had few links to lose (77, 123, 126); measurement
# counts left stale by a rebuild (21) or by a landmark leaving the fixed-lag window (120), so a
# variable GTSAM had removed was still asked for; a pose-guess refinement that moved a
# backwards-facing guess 200 km away (11); Tukey-weighted landmarks with no information (128).
# 95, 166, 250, 278 and 364 broke intermediate versions of those fixes (ties not applied by
# optimize_more; a last keyframe left free until the next update, with a NaN covariance from QR;
# a QR blow-up that named no variable for the recovery to act on, monocular).
_FUZZ_SEEDS = [1, 2, 3, 11, 21, 30, 34, 77, 95, 120, 123, 126, 128, 166, 250, 278, 364]


def _with_fuzz_seeds(seeds: list[int]) -> list[int]:
    """`seeds`, then 0..N-1 for VSLAM_FUZZ_SEEDS=N (a longer fuzz, on demand)."""
    more = range(int(os.environ.get("VSLAM_FUZZ_SEEDS", "0")))
    return seeds + [s for s in more if s not in seeds]


def _aligned_errors(run: FuzzRun, kfs: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (m) of the keyframes `kfs` and of the surviving landmarks of the scene,
    after aligning those keyframes' centres to the truth (SE(3); Sim(3) in monocular mode,
    whose scale comes from the guesses)."""
    poses = run.backend.poses()
    est = np.array([poses[k][:3, 3] for k in kfs])
    true = np.array([run.scene.world_from_cam[run.frame_of[k]][:3, 3] for k in kfs])
    R, t, s = umeyama(est, true, with_scale=run.config.mode == "mono")
    ids, points = run.backend.landmarks()
    real = ids < len(run.scene.landmarks)  # not the fuzzer's foreign ids
    lm_err = np.linalg.norm(s * points[real] @ R.T + t - run.scene.landmarks[ids[real]], axis=1)
    return np.linalg.norm(s * est @ R.T + t - true, axis=1), lm_err


def _accuracy_checked(config: BackendConfig) -> bool:
    """Whether a configuration is held to an accuracy bound. Not: no robust kernel (least
    squares is not robust to the fuzzers' outliers by definition); Tukey at the default k = 2
    (a redescending kernel that gives no weight to about 40 % of correct 3-dof stereo residuals
    at 1 px noise, so poses off by a guess's error stay there), and refine_pose_guess=False
    (the caller vouches for its guesses, which the fuzzers perturb by up to 0.2 rad and 1 m)."""
    return config.robust not in ("tukey", "none") and config.refine_pose_guess is not False


def _assert_sound(run: FuzzRun) -> None:
    """What a fuzzed back end must still give: finite poses, a map that did not diverge,
    (full smoothing) a determined last keyframe, and where the configuration is held to it
    (`_accuracy_checked`), an accuracy bound on the keyframes the fuzzer left clean and on the
    surviving landmarks: corrupted keyframes may be lost, but must not drag the rest away."""
    backend, config = run.backend, run.config
    poses = backend.poses()
    assert poses and all(np.isfinite(p).all() for p in poses.values())
    ids, points = backend.landmarks()
    # Nothing diverges: the scene spans 20 m and no landmark is accepted beyond max_depth.
    assert np.isfinite(points).all() and np.all(np.abs(points) < 10 * config.max_depth)
    if config.fixed_lag is None:
        try:
            cov = backend.marginal_covariance(backend.keyframe_ids[-1])
        except UndeterminedPoseError:
            pytest.fail("the last keyframe is not determined by the factors in the solver")
        assert np.isfinite(cov).all()
    clean = sorted(k for k in run.clean if k in poses)
    if not _accuracy_checked(config) or len(clean) < 3:
        return
    kf_err, lm_err = _aligned_errors(run, clean)
    # Bounds as fractions of the 20 m scene: 15 % stereo, 50 % monocular (see the README's
    # back-end robustness figures for the measured spread).
    bound = 3.0 if config.mode == "stereo" else 10.0
    assert np.median(kf_err) < bound, f"clean keyframes {np.median(kf_err):.2f} m off"
    if config.mode == "stereo":
        assert len(lm_err) >= 0.25 * len(run.scene.landmarks), "most of the map was lost"
    if len(lm_err):
        assert np.median(lm_err) < 1.2 * bound, f"landmarks {np.median(lm_err):.2f} m off"


def _clean_stereo_seeds(count: int) -> list[int]:
    """The first seeds in 0..count-1 whose drawn configuration is stereo and held to accuracy."""
    out = []
    for seed in range(count):
        _, config, _, _ = _fuzz_start(np.random.default_rng(seed), seed)
        if config.mode == "stereo" and _accuracy_checked(config):
            out.append(seed)
    return out


@pytest.mark.parametrize("seed", _clean_stereo_seeds(24))
def test_fuzzed_stereo_configurations_are_accurate_on_clean_input(seed: int) -> None:
    # The fuzzers' start (a configuration, guesses up to 0.2 rad and 1 m off) with clean
    # measurements: the back end must correct the guesses, not keep them (it kept them, and
    # made them worse, 0.3-1.2 m, before poor stereo guesses were refined; 2.4-5.1 cm now).
    rng = np.random.default_rng(seed)
    scene, config, guess, backend = _fuzz_start(rng, seed)
    for k, obs in enumerate(scene.frames):
        backend.add_keyframe(k, guess[k], obs.landmark_ids, obs.stereo)
        if k % 3 != 1:  # two keyframes staged in one update now and then
            backend.update()
    backend.update()
    run = FuzzRun(backend, config, scene, {k: k for k in range(16)}, set(range(16)))
    kf_err, lm_err = _aligned_errors(run, list(range(16)))
    assert np.median(kf_err) < 0.08 and kf_err.max() < 0.4
    assert np.median(lm_err) < 0.08


@pytest.mark.parametrize("seed", _with_fuzz_seeds(_FUZZ_SEEDS))
def test_hostile_input_never_breaks_the_back_end(seed: int) -> None:
    _assert_sound(_hostile_run(seed))


def test_loose_keyframe_groups_are_tied_to_the_last_anchored_keyframe() -> None:
    from vslam.backend.graph import loose_keyframes as _loose_keyframes

    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    K = gtsam.Cal3_S2Stereo(500.0, 500.0, 0.0, 320.0, 240.0, 0.5)
    z = gtsam.StereoPoint2(330.0, 300.0, 240.0)

    def sees(kf: int, lm: int) -> gtsam.NonlinearFactor:
        return gtsam.GenericStereoFactor3D(z, noise, X(kf), gtsam.symbol("l", lm), K)

    factors = [gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1))]
    factors += [f for lm in range(6) for f in (sees(0, lm), sees(1, lm))]  # 0-1: six shared
    factors += [sees(1, 10), sees(2, 10)]  # 2 shares one landmark only: loose
    factors += [f for lm in range(20, 26) for f in (sees(3, lm), sees(4, lm))]  # 3-4: a loose pair
    odometry = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    factors += [gtsam.BetweenFactorPose3(X(4), X(5), gtsam.Pose3(), odometry)]  # 5 hangs on 4
    assert _loose_keyframes(factors, [0, 1, 2, 3, 4, 5], min_shared=6) == [(2, 1), (3, 2)]
    assert _loose_keyframes(factors[1:], [0, 1, 2, 3, 4, 5], min_shared=6) == []  # no gauge


def _hostile_keywords_run(seed: int) -> FuzzRun:
    """Like `_hostile_run`, through add_keyframe's keyword arguments: monocular extras with
    gross errors, landmark guesses that are close, NaN, 1e6 m off or mirrored, odometry that is
    right, 100 m off or NaN (refused, then the keyframe is added without it), repeated and jumping
    timestamps, and gaps in the keyframe ids."""
    rng = np.random.default_rng(10_000 + seed)
    scene, config, guess, backend = _fuzz_start(
        rng,
        seed,
        ("extra_iterations", 0.2, lambda: int(rng.integers(1, 3))),
        ("mono_min_views", 0.2, lambda: int(rng.integers(2, 4))),
    )
    mode = config.mode
    kf, stamp = -1, 0.0
    frame_of: dict[int, int] = {}
    clean: set[int] = set()
    for k, obs in enumerate(scene.frames):
        meas = (obs.stereo if mode == "stereo" else obs.mono).copy()
        ids = obs.landmark_ids.copy()
        corrupt = rng.random() < 0.4 and k > 0
        if corrupt:
            sel = rng.random(len(ids)) < rng.uniform(0, 0.5)
            sigma = float(rng.choice([5, 300, 1e6]))
            meas[sel] += rng.normal(0, sigma, size=(int(sel.sum()), meas.shape[1]))
            if rng.random() < 0.3:
                meas[rng.random(len(ids)) < 0.2] = np.nan
        kw: dict = {}
        if mode == "stereo" and rng.random() < 0.3:
            sel = rng.random(len(ids)) < 0.3
            sigma = float(rng.choice([1, 100]))
            kw["mono_ids"] = ids[sel]
            kw["mono_uv"] = obs.mono[sel] + rng.normal(0, sigma, size=(int(sel.sum()), 2))
            corrupt |= sigma > 1
        if rng.random() < 0.3:
            guesses = {}
            for lid in ids[rng.random(len(ids)) < 0.3].tolist():
                r = rng.random()
                true = scene.landmarks[lid]
                if r < 0.5:
                    guesses[lid] = true + rng.normal(0, 0.1, 3)
                elif r < 0.7:
                    guesses[lid] = np.full(3, np.nan)
                elif r < 0.9:
                    guesses[lid] = true + rng.normal(0, 1e6, 3)
                    corrupt = True
                else:
                    guesses[lid] = -true
                    corrupt = True
            kw["landmark_guesses"] = guesses
        if rng.random() < 0.2 and k:
            r = rng.random()
            rel = np.linalg.inv(scene.world_from_cam[k - 1]) @ scene.world_from_cam[k]
            if r < 0.3:
                rel = np.full((4, 4), np.nan)
            elif r < 0.6:
                rel[:3, 3] += rng.normal(0, 100, 3)
                corrupt = True
            kw["odometry"] = rel
        if rng.random() < 0.3:
            stamp += float(rng.choice([0.0, 0.1, 5.0]))
            kw["timestamp"] = stamp
        kf += int(rng.integers(1, 4))
        g = guess[k].copy()
        r = rng.random()
        if r < 0.05 and k:
            g = np.full((4, 4), np.nan)
        elif r < 0.1:
            g[:3, :3] = g[:3, :3] @ np.diag([-1.0, 1.0, -1.0])
        elif r < 0.2:
            g[:3, 3] += rng.normal(0, 50, 3)
        if "odometry" in kw and not np.isfinite(kw["odometry"]).all():
            with pytest.raises(ValueError, match="odometry has non-finite entries"):
                backend.add_keyframe(kf, g, ids, meas, **kw)
            del kw["odometry"]
        backend.add_keyframe(kf, g, ids, meas, **kw)
        frame_of[kf] = k
        if not corrupt and r >= 0.2:
            clean.add(kf)
        if rng.random() < 0.8 or k == len(scene.frames) - 1:
            backend.update()
        if rng.random() < 0.05:
            backend.optimize_more(2)
    return FuzzRun(backend, config, scene, frame_of, clean)


# Each of these broke the back end before its fixes: a NaN odometry crashed in an SVD (12, 25,
# 52); landmarks that GTSAM had marginalised or removed were still asked for (3, 21, 29, 58),
# once leaving a keyframe with no pose to fall back on for a NaN guess (39); rebuilds that could
# not be recovered (5, 28); landmarks kilometres away after their keyframe, which had come with
# a guess 50 m off, was corrected (75, 102, 244, 285: monocular and stereo); rebuilds that no
# level recovered until the last resort (weak priors on every landmark, QR): 210, 543; landmarks
# that drifted kilometres away after their tests, left by a rebuild or a corrected keyframe,
# found by the sweep for landmarks beyond max_depth (stereo 152, 158, 556, 740; monocular 521,
# 625, 689, 771), and fixed-lag ones that only dropping them whole removed (201, 610).
_KEYWORD_FUZZ_SEEDS = [3, 5, 12, 21, 25, 28, 29, 39, 52, 58, 75, 102, 152, 158, 201, 210, 244]
_KEYWORD_FUZZ_SEEDS += [285, 521, 543, 556, 610, 625, 689, 740, 771]


# Known defect: a corrupted keyframe placed 50-130 m off drags the clean keyframes after it (its
# guess is beyond the refinement's reach, and a fallback start from the previous keyframe is
# only taken when it explains most sightings). strict: they fail today, and must leave this
# list when they pass. VSLAM_FUZZ_SEEDS=150 finds 6 more of 300 (see the README).
_DRAGGED_BY_A_FAR_KEYFRAME = {610, 740}


@pytest.mark.parametrize(
    "seed",
    [
        pytest.param(
            s,
            marks=pytest.mark.xfail(
                strict=True, reason="a far-off keyframe drags clean ones (known defect)"
            ),
        )
        if s in _DRAGGED_BY_A_FAR_KEYFRAME
        else s
        for s in _with_fuzz_seeds(_KEYWORD_FUZZ_SEEDS)
    ],
)
def test_hostile_keyword_arguments_never_break_the_back_end(seed: int) -> None:
    _assert_sound(_hostile_keywords_run(seed))


def test_landmark_keys_never_collide() -> None:
    from vslam.backend.graph import LandmarkKeys

    keys = LandmarkKeys()
    first = keys.key(0)
    # The old scheme, L(id * 64 + generation), gave landmark 0's 65th variable landmark 1's key.
    retired = {first} | {keys.renew(0) for _ in range(100)}
    assert keys.landmark_id(gtsam.symbol("l", 1)) == 1  # first variables are L(id)
    assert len(retired) == 101 and keys.key(1) not in retired
    assert keys.landmark_id(first) is None and keys.landmark_id(keys.key(0)) == 0
    assert keys.generation(0) == 100 and keys.generation(1) == 0


def test_keys_decode_as_gtsam_symbols_do() -> None:
    from vslam.backend.graph import MAX_LANDMARK_ID, LandmarkKeys, is_pose_key, keyframe_of

    keys = LandmarkKeys()
    for index in (0, 1, 12345, MAX_LANDMARK_ID - 1):
        for char in "xlm":
            key = gtsam.symbol(char, index)
            assert is_pose_key(key) == (char == "x")
            if char == "x":
                assert keyframe_of(key) == index
        assert keys.key(index) == gtsam.symbol("l", index)
        assert keys.landmark_id(gtsam.symbol("l", index)) == index
        assert keys.landmark_id(gtsam.symbol("x", index)) is None
    renewed = keys.renew(7)
    assert keys.key(7) == renewed and keys.landmark_id(gtsam.symbol("l", 7)) is None


def test_reports_are_bounded_and_stats_count_the_whole_run() -> None:
    scene = circle_scene(3, 20)
    backend = Isam2Backend(scene.camera, BackendConfig())
    backend.add_keyframe(0, scene.world_from_cam[0])
    maxlen = backend.reports.maxlen
    assert maxlen is not None
    for k in range(maxlen + 10):
        if k:
            backend.add_keyframe(k, scene.world_from_cam[0])  # no sightings: an odometry tie
        backend.update()
    assert len(backend.reports) == maxlen
    assert backend.stats.updates == maxlen + 10 and backend.stats.recoveries == 0
    assert backend.reports[-1].keyframe_ids == (maxlen + 9,)


def test_negative_landmark_ids_are_refused_at_the_door() -> None:
    scene = circle_scene(3, 20)
    backend = Isam2Backend(scene.camera, BackendConfig())
    obs = scene.frames[0]
    ids = obs.landmark_ids.copy()
    ids[0] = -1
    with pytest.raises(ValueError, match=r"landmark_ids must be in \[0, 2\*\*56\)"):
        backend.add_keyframe(0, scene.world_from_cam[0], ids, obs.stereo)
    with pytest.raises(ValueError, match="landmark_guesses has id -3"):
        backend.add_keyframe(0, scene.world_from_cam[0], landmark_guesses={-3: np.zeros(3)})
    backend.add_keyframe(0, scene.world_from_cam[0], obs.landmark_ids, obs.stereo)  # unchanged
    assert backend.update().new_landmarks > 0
