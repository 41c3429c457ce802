"""Back-end benchmark: incremental iSAM2 vs batch re-solves, fixed-lag scaling, a real BA problem.

Prints one `name = value` summary line per figure. Not a test: nothing here asserts timings.

    python benchmarks/backend.py [--sizes 50 100 200 400] [--spacing-deg 3.6]
        [--view-angle-deg 30] [--open-path-sizes 200] [--open-path-variants revisits no_revisits]
        [--skip-batch-above 400]
        [--only circle|open_path|fixed_lag|real|real_variants]
"""

from __future__ import annotations

import argparse
import logging
import resource
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
from backend_real_ba import real_ba, real_ba_variants
from bench_report import summary
from gtsam.symbol_shorthand import X

from vslam.backend import BackendConfig, Isam2Backend
from vslam.geometry import pose_error
from vslam.geometry.gtsam_adapter import matrix_from_pose3, pose3_from_matrix
from vslam.synthetic import (
    Scene,
    circle_scene,
    load_kitti_poses,
    perturb_poses,
    trajectory_scene,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
log = logging.getLogger("bench.backend")
# A landmark sighted again this many keyframes after its previous sighting: the path came back.
REVISIT_GAP = 50


def mean_pose_error(est: dict[int, np.ndarray], truth: np.ndarray) -> float:
    return float(np.mean([pose_error(est[k], truth[k])[0] for k in est]))


def print_covisibility(scene: Scene, tag: str) -> None:
    """How densely the scene's cameras share landmarks, the figure that bounds iSAM2's gain.

    A new keyframe's factors reach every landmark it sees, and an exact update re-eliminates
    the keyframes that share those landmarks (its covisible set) together: the larger that
    fraction of the trajectory, the closer one incremental update comes to one batch iteration.
    """
    observers: dict[int, list[int]] = {}
    for k, obs in enumerate(scene.frames):
        for lid in obs.landmark_ids.tolist():
            observers.setdefault(lid, []).append(k)
    n = len(scene.frames)
    covisible = [set() for _ in range(n)]
    for cams in observers.values():
        for k in cams:
            covisible[k].update(cams)
    summary(f"mean_track_length@{tag}", float(np.mean([len(c) for c in observers.values()])))
    summary(f"max_track_length@{tag}", float(max(len(c) for c in observers.values())))
    summary(
        f"covisible_fraction@{tag}", float(np.mean([(len(c) - 1) / (n - 1) for c in covisible]))
    )


def isam2_vs_batch(
    n: int, run_batch: bool, spacing_deg: float | None = None, view_angle_deg: float | None = None
) -> None:
    """Circle scene with n keyframes: iSAM2 per keyframe vs batch LM re-solve per keyframe.

    By default the n cameras share one revolution (denser as n grows). With `spacing_deg` they
    keep that angular spacing and go round as many times as needed (revisits, as a robot
    circling a site would), which keeps the scene's density fixed. `view_angle_deg` (the
    scene's `max_view_angle_deg`, 60 by default) sets the arc over which each landmark is seen,
    and with it how many keyframes share landmarks (the covisibility line).
    """
    turns = 1.0 if spacing_deg is None else n * spacing_deg / 360.0
    scene = circle_scene(
        num_cameras=n,
        num_landmarks=2000,
        pixel_noise=1.0,
        turns=turns,
        helix_height=0.0 if spacing_deg is None else 0.5 * turns,
        seed=0,
        **({} if view_angle_deg is None else {"max_view_angle_deg": view_angle_deg}),
    )
    tag = f"{n}" if spacing_deg is None else f"{n},spacing{spacing_deg:g}deg"
    if view_angle_deg is not None:
        tag += f",view{view_angle_deg:g}deg"
    print_covisibility(scene, tag)
    guess = perturb_poses(scene.world_from_cam, 0.01, 0.1, seed=1)
    compare_incremental_and_batch(scene, tag, run_batch, lambda k, backend: guess[k])


def kitti00_path_scene(num_keyframes: int, what: str) -> Scene | None:
    """Landmarks along KITTI 00's ground-truth path, every third frame a keyframe; None (and a
    line saying `what` was skipped) when the data is absent."""
    gt_path = DATA / "kitti00_gt" / "KITTI_00_gt.txt"
    if not gt_path.exists():
        print(f"{what}: skipped ({gt_path} not present)")
        return None
    poses = load_kitti_poses(str(gt_path))[::3][:num_keyframes]
    return trajectory_scene(poses, pixel_noise=1.0, seed=0)


def revisit_keyframes(scene: Scene, gap: int = REVISIT_GAP) -> set[int]:
    """Keyframes that see a landmark again `gap` or more keyframes after its previous sighting:
    the path came back (KITTI 00 revisits its streets), and the landmarks shared with the earlier
    pass close a loop."""
    last_seen: dict[int, int] = {}
    out: set[int] = set()
    for k, obs in enumerate(scene.frames):
        for lid in obs.landmark_ids.tolist():
            if k - last_seen.get(lid, k) >= gap:
                out.add(k)
            last_seen[lid] = k
    return out


def without_revisits(scene: Scene, gap: int = REVISIT_GAP) -> Scene:
    """The scene as a front end without place recognition sees it: a landmark sighted again
    `gap` or more keyframes after its previous sighting gets a new id (its position is copied),
    so the path has no loop and every landmark is seen over one short stretch."""
    landmarks = list(scene.landmarks)
    current: dict[int, int] = {}  # scene landmark -> id in the new scene
    last_seen: dict[int, int] = {}
    frames = []
    for k, obs in enumerate(scene.frames):
        ids = obs.landmark_ids.copy()
        for i, lid in enumerate(obs.landmark_ids.tolist()):
            if lid in last_seen and k - last_seen[lid] >= gap:
                current[lid] = len(landmarks)
                landmarks.append(scene.landmarks[lid])
            last_seen[lid] = k
            ids[i] = current.get(lid, lid)
        frames.append(replace(obs, landmark_ids=ids))
    return replace(scene, landmarks=np.array(landmarks), frames=frames)


def odometry_guesses(scene: Scene) -> Callable[[int, Isam2Backend], np.ndarray]:
    """Pose guesses as a front end gives them: the back end's previous estimate composed with a
    noisy relative motion (0.001 rad, 0.02 m per keyframe)."""
    noisy = perturb_poses(scene.world_from_cam, 0.001, 0.02, seed=1)

    def guess(k: int, backend: Isam2Backend) -> np.ndarray:
        if k == 0:
            return scene.world_from_cam[0]
        rel = np.linalg.inv(scene.world_from_cam[k - 1]) @ noisy[k]
        return backend.pose(k - 1) @ rel

    return guess


def isam2_vs_batch_open_path(n: int, run_batch: bool, revisits: bool = True) -> None:
    """The same comparison along KITTI 00's real path (full smoothing, no window), where each
    landmark is seen over a short stretch of the path. Beyond keyframe ~430 the path comes back
    to streets it drove (`revisit_keyframes`): with `revisits` the landmarks seen again close
    loops there; without, they get new ids (`without_revisits`) and the path stays open."""
    scene = kitti00_path_scene(n, "open_path")
    if scene is None:
        return
    tag = f"{n},kitti00_path" if revisits else f"{n},kitti00_path_no_revisits"
    if not revisits:
        scene = without_revisits(scene)
    print_covisibility(scene, tag)
    compare_incremental_and_batch(scene, tag, run_batch, odometry_guesses(scene))


def compare_incremental_and_batch(
    scene: Scene,
    tag: str,
    run_batch: bool,
    guess_of: Callable[[int, Isam2Backend], np.ndarray],
) -> None:
    """Feed `scene` keyframe by keyframe to iSAM2, then re-solve the same factors with batch LM
    (warm-started) after every keyframe; print the cumulative times, their ratio and errors.

    `guess_of(k, backend)` gives keyframe k's (4, 4) world_from_cam initial guess; batch LM
    starts each new pose from the same guess iSAM2 got.
    """
    n = len(scene.frames)
    backend = Isam2Backend(scene.camera, BackendConfig())
    per_update = []
    guesses = []
    t0, c0 = time.perf_counter(), time.process_time()
    for k, obs in enumerate(scene.frames):
        t = time.perf_counter()
        guesses.append(guess_of(k, backend))
        backend.add_keyframe(k, guesses[-1], obs.landmark_ids, obs.stereo)
        backend.update()
        per_update.append(time.perf_counter() - t)
    isam_total = time.perf_counter() - t0
    isam_cpu = time.process_time() - c0
    isam_err = mean_pose_error(backend.poses(), scene.world_from_cam)
    summary(f"isam2_total_s@{tag}", isam_total, "s")
    summary(f"isam2_ms_per_update@{tag}", 1e3 * isam_total / n, "ms")
    summary(f"isam2_ms_last_update@{tag}", 1e3 * per_update[-1], "ms")
    summary(f"isam2_mean_pose_error@{tag}", isam_err, "m")
    print_update_costs(backend, scene, tag, 1e3 * np.asarray(per_update))
    by_pose = factors_by_keyframe(backend)
    lin = backend.linearization_point()
    if not run_batch:
        # Re-solving after every keyframe is out of reach; one warm-started re-solve at a few
        # sizes gives the batch figure at the same sizes.
        for k in sample_keyframes(n):
            ms, iterations = batch_resolve_at(by_pose, lin, guesses, k)
            summary(f"batch_ms_per_solve_at{k}@{tag}", ms, "ms")
            summary(f"batch_lm_iterations_at{k}@{tag}", iterations)
        return
    # Batch: the same factors, re-solved from scratch (warm-started) after every keyframe.
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(20)
    params.setRelativeErrorTol(1e-5)
    solve_s, solve_iterations = [], []
    t0, c0 = time.perf_counter(), time.process_time()
    batch_est = gtsam.Values()
    for k in range(n):
        for f in by_pose.get(k, []):
            graph.push_back(f)
        for key in {key for f in by_pose.get(k, []) for key in f.keys()}:
            if values.exists(key):
                continue
            sym = gtsam.Symbol(key)
            if sym.chr() == ord("x"):
                values.insert(key, pose3_from_matrix(guesses[sym.index()]))
            else:
                values.insert(key, lin.atPoint3(key))
        t = time.perf_counter()
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        batch_est = optimizer.optimize()
        solve_s.append(time.perf_counter() - t)
        solve_iterations.append(optimizer.iterations())
        values = batch_est
    batch_total = time.perf_counter() - t0
    batch_cpu = time.process_time() - c0
    batch_poses = {k: matrix_from_pose3(batch_est.atPose3(X(k))) for k in range(n)}
    summary(f"batch_total_s@{tag}", batch_total, "s")
    summary(f"batch_ms_per_update@{tag}", 1e3 * batch_total / n, "ms")
    summary(f"batch_lm_iterations_per_solve@{tag}", sum(solve_iterations) / n)
    summary(f"batch_mean_pose_error@{tag}", mean_pose_error(batch_poses, scene.world_from_cam), "m")
    summary(f"isam2_vs_batch_ratio@{tag}", batch_total / isam_total)
    summary(f"isam2_vs_batch_cpu_ratio@{tag}", batch_cpu / isam_cpu)
    # The same comparison per update, over the last 10 keyframes (the ratio above is over the
    # whole run, whose early updates re-eliminate nearly everything), and what bounds it: one
    # iSAM2 update against one batch LM iteration on the same graph. The per-update ratio is
    # (LM iterations per solve) divided by that fraction.
    isam_last10_ms = 1e3 * float(np.mean(per_update[-10:]))
    batch_last10_ms = 1e3 * float(np.mean(solve_s[-10:]))
    lm_iteration_ms = 1e3 * sum(solve_s[-10:]) / max(1, sum(solve_iterations[-10:]))
    summary(f"isam2_ms_per_update_last10@{tag}", isam_last10_ms, "ms")
    summary(f"batch_ms_per_solve_last10@{tag}", batch_last10_ms, "ms")
    summary(f"batch_lm_iterations_per_solve_last10@{tag}", float(np.mean(solve_iterations[-10:])))
    summary(f"batch_ms_per_lm_iteration_last10@{tag}", lm_iteration_ms, "ms")
    summary(f"isam2_update_over_lm_iteration_last10@{tag}", isam_last10_ms / lm_iteration_ms)
    summary(f"isam2_vs_batch_ratio_last10@{tag}", batch_last10_ms / isam_last10_ms)


def sample_keyframes(n: int) -> list[int]:
    """The keyframes at which per-update costs are compared: 100 (when the run goes 10 beyond
    it) and 1000, or the last keyframe of a shorter run."""
    return ([100] if n > 110 else []) + [min(1000, n - 1)]


def window_mean(values: np.ndarray, k: int, half: int = 10) -> float:
    """Mean of `values` over keyframes k - half .. k + half (those the run has)."""
    return float(np.mean(values[max(0, k - half) : k + half + 1]))


def print_update_costs(backend: Isam2Backend, scene: Scene, tag: str, ms: np.ndarray) -> None:
    """The distribution of per-update milliseconds `ms` (N,): p50, p95, max, the mean around
    keyframes 100 and 1000 and their ratio (iSAM2's promise: cost that does not grow with the
    map), the share of the updates that close loops on revisited streets, and the largest
    updates with what iSAM2 did in them."""
    summary(f"isam2_update_ms_p50@{tag}", float(np.percentile(ms, 50)), "ms")
    summary(f"isam2_update_ms_p95@{tag}", float(np.percentile(ms, 95)), "ms")
    summary(f"isam2_update_ms_max@{tag}", float(ms.max()), "ms")
    ks = sample_keyframes(len(ms))
    for k in ks:
        summary(f"isam2_ms_per_update_around{k}@{tag}", window_mean(ms, k), "ms")
    if len(ks) == 2:
        ratio = window_mean(ms, ks[1]) / window_mean(ms, ks[0])
        summary(f"isam2_ratio_around{ks[1]}_vs_{ks[0]}@{tag}", ratio, "(target <= 2)")
    revisits = revisit_keyframes(scene)
    loop = np.array([k in revisits for k in range(len(ms))])
    summary(f"isam2_revisit_updates@{tag}", int(loop.sum()))
    summary(f"isam2_revisit_share_of_time@{tag}", float(ms[loop].sum() / ms.sum()))
    if (~loop).any():
        summary(f"isam2_update_ms_p95_open@{tag}", float(np.percentile(ms[~loop], 95)), "ms")
        summary(f"isam2_update_ms_max_open@{tag}", float(ms[~loop].max()), "ms")
    if loop.any():
        summary(f"isam2_update_ms_mean_revisit@{tag}", float(ms[loop].mean()), "ms")
    reports = {r.keyframe_ids[0]: r for r in backend.reports if r.keyframe_ids}
    for k in np.argsort(ms)[::-1][:5].tolist():
        r = reports.get(k)
        what = (
            f", {r.variables_relinearized} relinearised, {r.variables_reeliminated} "
            f"re-eliminated of {r.cliques} cliques"
            if r is not None
            else ""
        )
        print(
            f"largest_update@{tag} = keyframe {k}: {ms[k]:.0f} ms{what}"
            f"{', revisit' if k in revisits else ''}",
            flush=True,
        )


def factors_by_keyframe(backend: Isam2Backend) -> dict[int, list[gtsam.NonlinearFactor]]:
    """The back end's factors, grouped by the newest keyframe each involves."""
    graph_all = backend.factor_graph()
    by_pose: dict[int, list[gtsam.NonlinearFactor]] = {}
    for i in range(graph_all.size()):
        f = graph_all.at(i)
        keys = f.keys()
        pose_keys = [gtsam.Symbol(k).index() for k in keys if gtsam.Symbol(k).chr() == ord("x")]
        by_pose.setdefault(max(pose_keys) if pose_keys else 0, []).append(f)
    return by_pose


def batch_resolve_at(
    by_pose: dict[int, list[gtsam.NonlinearFactor]],
    lin: gtsam.Values,
    guesses: list[np.ndarray],
    k: int,
) -> tuple[float, int]:
    """One batch LM re-solve when keyframe k arrives: the factors of keyframes 0..k, started
    from iSAM2's final estimate with keyframe k at its guess (as the per-keyframe re-solve
    starts it). Returns (milliseconds, LM iterations)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for j in range(k + 1):
        for f in by_pose.get(j, []):
            graph.push_back(f)
            for key in f.keys():
                if values.exists(key):
                    continue
                sym = gtsam.Symbol(key)
                if sym.chr() == ord("x"):
                    pose = guesses[k] if sym.index() == k else matrix_from_pose3(lin.atPose3(key))
                    values.insert(key, pose3_from_matrix(pose))
                else:
                    values.insert(key, lin.atPoint3(key))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(20)
    params.setRelativeErrorTol(1e-5)
    t = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    optimizer.optimize()
    return 1e3 * (time.perf_counter() - t), optimizer.iterations()


def fixed_lag_scaling(num_keyframes: int, lag: int) -> None:
    """Fixed-lag smoothing along KITTI 00's real path: per-update cost at keyframe 100 vs 1000."""
    scene = kitti00_path_scene(num_keyframes, "fixed_lag")
    if scene is None:
        return
    guess_of = odometry_guesses(scene)
    backend = Isam2Backend(scene.camera, BackendConfig(fixed_lag=lag))
    times = []
    cpu_times = []
    for k, obs in enumerate(scene.frames):
        g = guess_of(k, backend)
        t, c = time.perf_counter(), time.process_time()
        backend.add_keyframe(k, g, obs.landmark_ids, obs.stereo)
        backend.update()
        times.append(time.perf_counter() - t)
        cpu_times.append(time.process_time() - c)
    ms = 1e3 * np.asarray(times)
    cpu_ms = 1e3 * np.asarray(cpu_times)

    def around(values: np.ndarray, k: int) -> float:
        lo, hi = max(0, k - 25), min(len(values), k + 25)
        return float(np.median(values[lo:hi]))

    for k in (100, 250, 500, 750, 1000):
        if k < len(ms):
            summary(f"fixed_lag_ms_per_update@{k}", around(ms, k), "ms")
            summary(f"fixed_lag_cpu_ms_per_update@{k}", around(cpu_ms, k), "ms")
    at100, at1000 = around(ms, 100), around(ms, min(1000, len(ms) - 1))
    summary("fixed_lag_keyframes", len(ms))
    summary("fixed_lag_observations", scene.num_observations)
    summary("fixed_lag_ratio_1000_vs_100", at1000 / at100)
    summary(
        "fixed_lag_cpu_ratio_1000_vs_100",
        around(cpu_ms, min(1000, len(ms) - 1)) / around(cpu_ms, 100),
    )
    est = backend.poses()
    traj = np.array([est[k] for k in range(len(scene.frames))])
    from vslam.eval import ate

    summary("fixed_lag_ate_rmse", ate(traj, scene.world_from_cam).rmse, "m")
    summary(
        "fixed_lag_path_length",
        float(np.sum(np.linalg.norm(np.diff(scene.world_from_cam[:, :3, 3], axis=0), axis=1))),
        "m",
    )
    summary("peak_rss_mb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "MB")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200, 400])
    parser.add_argument("--skip-batch-above", type=int, default=400)
    parser.add_argument(
        "--spacing-deg",
        type=float,
        default=None,
        help="keep this camera spacing and add turns instead of densifying one circle",
    )
    parser.add_argument(
        "--view-angle-deg",
        type=float,
        default=None,
        help="circle scene: landmarks seen within this angle of their normal (default 60)",
    )
    parser.add_argument(
        "--open-path-sizes",
        type=int,
        nargs="*",
        default=[200],
        help="keyframes of the KITTI 00 open-path comparison (none to skip)",
    )
    parser.add_argument(
        "--open-path-variants",
        nargs="+",
        choices=["revisits", "no_revisits"],
        default=["revisits"],
        help="open path as driven (revisited streets close loops) and/or with the landmarks "
        "seen again given new ids (no loop)",
    )
    parser.add_argument("--fixed-lag-keyframes", type=int, default=1100)
    parser.add_argument("--lag", type=int, default=10)
    parser.add_argument(
        "--only",
        choices=["circle", "open_path", "fixed_lag", "real", "real_variants"],
        default=None,
        help="run one part (real_variants runs only when asked: about 4 minutes)",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.only in (None, "circle"):
        for n in args.sizes:
            isam2_vs_batch(
                n,
                run_batch=n <= args.skip_batch_above,
                spacing_deg=args.spacing_deg,
                view_angle_deg=args.view_angle_deg,
            )
    if args.only in (None, "open_path"):
        for n in args.open_path_sizes:
            for variant in args.open_path_variants:
                isam2_vs_batch_open_path(n, n <= args.skip_batch_above, variant == "revisits")
    if args.only in (None, "fixed_lag"):
        fixed_lag_scaling(args.fixed_lag_keyframes, args.lag)
    if args.only in (None, "real"):
        real_ba(DATA / "kitti00_ba")
    if args.only == "real_variants":
        real_ba_variants(DATA / "kitti00_ba")
    return 0


if __name__ == "__main__":
    sys.exit(main())
