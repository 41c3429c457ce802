"""Loop-closure benchmark: what closing a loop in iSAM2 costs, against a batch LM re-solve.

A drifted synthetic loop (a car-like camera once round a circle, front-end ids that restart
after gaps, a tracking loss and the revisit) is fed to the back end keyframe by keyframe; then
the loop is closed by one route:

- `fuse`: the duplicates of the revisit are fused into the landmarks they duplicate;
- `loop`: a relative-pose loop factor between the last and the first keyframe;
- `pose_graph`: the pose-graph route (`correct_loop_with_pose_graph`), then fusion.

For each it prints the loop-closing update's time, the variables it re-eliminated and
relinearised, the settling iterations after it, a batch Levenberg-Marquardt re-solve of the same
factor graph from the same (drifted) estimate, their ratio (target: the update at most 1/5 of
the batch), and the ATE (SE3-aligned, m) and end-point error before and after. With the KITTI 00
ground truth present the same runs on its path up to its first revisit.

    python benchmarks/loops.py [--keyframes 240] [--radius 60] [--routes fuse loop pose_graph]
        [--scenes loss drift kitti00]

Prints one `name = value` summary line per figure. Not a test: nothing here asserts timings.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from vslam.backend import BackendConfig, Isam2Backend, batch_optimize
from vslam.eval import ate
from vslam.geometry import exp_se3
from vslam.geometry.gtsam_adapter import matrix_from_pose3
from vslam.synthetic import Scene, load_kitti_poses, perturb_poses, trajectory_scene
from vslam.synthetic.revisits import circle_path, split_tracks

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
LOOP_SIGMAS = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])
# What dead-reckoned odometry over a tracking loss gets wrong: 0.05 rad of yaw, 0.42 m.
ODOMETRY_ERROR = exp_se3(np.array([0.0, 0.05, 0.0, 0.3, 0.0, 0.3]))
SETTLE_ITERATIONS = 3


def summary(name: str, value: float, unit: str = "") -> None:
    print(f"{name} = {value:.4g}{(' ' + unit) if unit else ''}", flush=True)


@dataclass(frozen=True)
class LoopCase:
    """A scene to close: front-end ids, where the odometry is wrong, and the loop itself.

    Attributes:
        tag: the figures' suffix.
        scene: front-end ids (split tracks).
        cut: keyframe whose odometry bridges a tracking loss with `ODOMETRY_ERROR` (None: none).
        kf_old, kf_new: the loop's keyframes (kf_new sees kf_old's place again).
        pairs: (P, 2) (duplicate_id, kept_id) of the revisit's landmarks.
    """

    tag: str
    scene: Scene
    cut: int | None
    kf_old: int
    kf_new: int
    pairs: np.ndarray


def revisit_pairs(scene: Scene, duplicates: dict[int, int], new_from: int, old_before: int):
    """(P, 2) pairs whose duplicate run starts at or after `new_from` and whose kept landmark
    was first seen before `old_before`."""
    first: dict[int, int] = {}
    for k, obs in enumerate(scene.frames):
        for lid in obs.landmark_ids.tolist():
            first.setdefault(lid, k)
    rows = [(d, o) for d, o in duplicates.items() if first[d] >= new_from and first[o] < old_before]
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


def circle_case(n: int, radius: float, loss: bool) -> LoopCase:
    poses = circle_path(n, radius)
    cut = n // 2 if loss else None
    scene, duplicates = split_tracks(
        trajectory_scene(poses, pixel_noise=1.0, seed=0), 3, (cut,) if cut else ()
    )
    pairs = revisit_pairs(scene, duplicates, n - n // 8, n // 8)
    tag = f"{n},circle{radius:g}m," + ("loss" if loss else "drift")
    return LoopCase(tag, scene, cut, 0, n - 1, pairs)


def kitti00_case() -> LoopCase | None:
    """KITTI 00's path (every third frame) up to its first revisit; None without the data."""
    gt_path = DATA / "kitti00_gt" / "KITTI_00_gt.txt"
    if not gt_path.exists():
        print(f"kitti00: skipped ({gt_path} not present)")
        return None
    poses = load_kitti_poses(str(gt_path))[::3]
    centres = poses[:, :3, 3]
    for k in range(len(poses)):
        earlier = centres[: max(0, k - 100)]
        if len(earlier) and np.linalg.norm(earlier - centres[k], axis=1).min() < 5.0:
            old = int(np.linalg.norm(earlier - centres[k], axis=1).argmin())
            break
    else:
        print("kitti00: skipped (no revisit)")
        return None
    scene, duplicates = split_tracks(trajectory_scene(poses[: k + 1], pixel_noise=1.0, seed=0))
    pairs = revisit_pairs(scene, duplicates, k - 20, old + 20)
    return LoopCase(f"{k + 1},kitti00", scene, None, old, k, pairs)


def drifted_backend(case: LoopCase) -> Isam2Backend:
    """The case fed keyframe by keyframe with front-end guesses (previous estimate times a
    noisy relative motion), the odometry over the tracking loss off by `ODOMETRY_ERROR`."""
    truth = case.scene.world_from_cam
    noisy = perturb_poses(truth, 0.001, 0.02, seed=1)
    backend = Isam2Backend(case.scene.camera, BackendConfig())
    for k, obs in enumerate(case.scene.frames):
        odometry = None
        guess = truth[0]
        if k > 0:
            rel = np.linalg.inv(truth[k - 1]) @ noisy[k]
            if k == case.cut:
                rel = odometry = rel @ ODOMETRY_ERROR
            guess = backend.pose(k - 1) @ rel
        backend.add_keyframe(k, guess, obs.landmark_ids, obs.stereo, odometry=odometry)
        backend.update()
    return backend


def trajectory_errors(poses: dict[int, np.ndarray], truth: np.ndarray) -> tuple[float, float]:
    """(ATE rmse after SE3 alignment, end-point error without alignment), metres."""
    traj = np.array([poses[k] for k in range(len(truth))])
    return ate(traj, truth).rmse, float(np.linalg.norm(traj[-1, :3, 3] - truth[-1, :3, 3]))


def close(case: LoopCase, route: str) -> None:
    """Close the case's loop by `route` and print what it cost against batch LM."""
    tag = f"{route}@{case.tag}"
    truth = case.scene.world_from_cam
    backend = drifted_backend(case)
    ate_before, end_before = trajectory_errors(backend.poses(), truth)
    start = backend.estimate()
    a_from_b = np.linalg.inv(truth[case.kf_old]) @ truth[case.kf_new]
    metres, degrees = backend.loop_correction(case.kf_old, case.kf_new, a_from_b)
    summary(f"loop_correction_m@{tag}", metres, "m")
    summary(f"loop_correction_deg@{tag}", degrees, "deg")
    summary(f"fused_pairs@{tag}", len(case.pairs))
    if route == "fuse":
        backend.fuse_landmarks(case.pairs)
        report = backend.update()
    elif route == "loop":
        backend.add_loop(case.kf_old, case.kf_new, a_from_b, LOOP_SIGMAS)
        report = backend.update()
    else:
        report, graph_report = backend.correct_loop_with_pose_graph(
            case.kf_old, case.kf_new, a_from_b, LOOP_SIGMAS
        )
        summary(f"pose_graph_ms@{tag}", graph_report.duration_ms, "ms")
        summary(f"pose_graph_iterations@{tag}", graph_report.iterations)
        backend.fuse_landmarks(case.pairs)
        fused = backend.update()
        summary(f"fuse_after_pose_graph_ms@{tag}", fused.duration_ms, "ms")
    ate_update, end_update = trajectory_errors(backend.poses(), truth)
    t = time.perf_counter()
    backend.optimize_more(SETTLE_ITERATIONS)
    settle_ms = 1e3 * (time.perf_counter() - t)
    ate_after, end_after = trajectory_errors(backend.poses(), truth)
    # Batch: the same factor graph, from the same drifted estimate.
    graph = backend.factor_graph()
    init = gtsam.Values()
    now = backend.estimate()
    for key in graph.keyVector():
        src = start if start.exists(key) else now
        if gtsam.Symbol(key).chr() == ord("x"):
            init.insert(key, src.atPose3(key))
        else:
            init.insert(key, src.atPoint3(key))
    t = time.perf_counter()
    batch = batch_optimize(graph, init, relative_error_tol=1e-5, absolute_error_tol=1e-5)
    batch_ms = 1e3 * (time.perf_counter() - t)
    batch_poses = {
        k: matrix_from_pose3(batch.atPose3(gtsam.symbol("x", k))) for k in range(len(truth))
    }
    ate_batch, _ = trajectory_errors(batch_poses, truth)
    summary(f"loop_update_ms@{tag}", report.duration_ms, "ms")
    summary(f"loop_update_reeliminated@{tag}", report.variables_reeliminated)
    summary(f"loop_update_relinearized@{tag}", report.variables_relinearized)
    summary(f"loop_update_refactorized@{tag}", float(report.refactorized))
    summary(f"variables@{tag}", graph.keys().size())
    summary(f"settle_ms_{SETTLE_ITERATIONS}_iterations@{tag}", settle_ms, "ms")
    summary(f"batch_lm_ms@{tag}", batch_ms, "ms")
    summary(f"loop_update_over_batch@{tag}", report.duration_ms / batch_ms)
    summary(f"loop_update_and_settle_over_batch@{tag}", (report.duration_ms + settle_ms) / batch_ms)
    summary(f"ate_before@{tag}", ate_before, "m")
    summary(f"ate_after_update@{tag}", ate_update, "m")
    summary(f"ate_after@{tag}", ate_after, "m")
    summary(f"ate_batch@{tag}", ate_batch, "m")
    summary(f"endpoint_error_before@{tag}", end_before, "m")
    summary(f"endpoint_error_after_update@{tag}", end_update, "m")
    summary(f"endpoint_error_after@{tag}", end_after, "m")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--keyframes", type=int, default=240)
    parser.add_argument("--radius", type=float, default=60.0)
    parser.add_argument(
        "--routes",
        nargs="+",
        choices=["fuse", "loop", "pose_graph"],
        default=["fuse", "loop", "pose_graph"],
    )
    parser.add_argument(
        "--scenes",
        nargs="+",
        choices=["loss", "drift", "kitti00"],
        default=["loss", "drift", "kitti00"],
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cases: list[LoopCase] = []
    for scene in args.scenes:
        if scene == "kitti00":
            case = kitti00_case()
            if case is not None:
                cases.append(case)
        else:
            cases.append(circle_case(args.keyframes, args.radius, loss=scene == "loss"))
    for case in cases:
        for route in args.routes:
            close(case, route)
    return 0


if __name__ == "__main__":
    sys.exit(main())
