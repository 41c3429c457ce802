"""The real BA part of `benchmarks/backend.py`: KITTI 00's bundle-adjustment problem (250 frames,
125k monocular observations, ../shared/data/kitti00_ba) solved incrementally by iSAM2 and by one
batch LM, and its variants (every 2nd/3rd frame, reversed, late starts, a window, a skip).

Run through `python benchmarks/backend.py --only real|real_variants`.
"""

from __future__ import annotations

import time
from pathlib import Path

import gtsam
import numpy as np
from bench_report import summary
from gtsam.symbol_shorthand import L, X
from scipy.linalg import expm

from vslam.backend import BackendConfig, Isam2Backend
from vslam.geometry import PinholeCamera
from vslam.geometry.gtsam_adapter import cal3_s2, matrix_from_pose3, pose3_from_matrix

__all__ = ["real_ba", "real_ba_variants"]


def load_kitti00_ba(folder: Path) -> tuple[PinholeCamera, np.ndarray, np.ndarray, list]:
    """The kitti00_ba problem: camera, (N,4,4) initial world_from_cam, (M,3) landmarks, obs."""
    K = np.loadtxt(folder / "K.txt")
    camera = PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    hidden = np.loadtxt(folder / "hidden_state.txt")
    obs_raw = np.loadtxt(folder / "observations.txt")
    n, m = int(obs_raw[0]), int(obs_raw[1])
    twists = hidden[: 6 * n].reshape(n, 6)
    landmarks = hidden[6 * n :].reshape(m, 3)
    poses = np.empty((n, 4, 4))
    for i, tw in enumerate(twists):
        v, w = tw[:3], tw[3:]
        xi = np.zeros((4, 4))
        xi[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        xi[:3, 3] = v
        poses[i] = expm(xi)
    frames = []
    i = 2
    for _ in range(n):
        k = int(obs_raw[i])
        i += 1
        rowcol = obs_raw[i : i + 2 * k].reshape(k, 2)
        i += 2 * k
        ids = obs_raw[i : i + k].astype(np.int64) - 1
        i += k
        frames.append((ids, rowcol[:, ::-1].copy()))  # (row, col) -> (u, v)
    return camera, poses, landmarks, frames


def reprojection_rmse(camera: PinholeCamera, poses: dict, points: dict, frames: list) -> float:
    errs = []
    for k, (ids, uv) in enumerate(frames):
        if k not in poses:
            continue
        T = np.linalg.inv(poses[k])
        for lid, z in zip(ids.tolist(), uv, strict=True):
            if lid not in points:
                continue
            p = T[:3, :3] @ points[lid] + T[:3, 3]
            if p[2] <= 0:
                continue
            errs.append(np.sum((camera.project(p)[0] - z) ** 2))
    return float(np.sqrt(np.mean(errs)))


REAL_BA_CONFIG = BackendConfig(mode="mono", mono_min_views=2, mono_min_parallax_deg=0.5)
THREE_VIEWS = {"mono_min_views": 3, "mono_min_parallax_deg": 1.5}  # the library default rule


def incremental_real_ba(
    camera: PinholeCamera,
    poses: np.ndarray,
    landmarks: np.ndarray,
    frames: list,
    config: BackendConfig,
) -> Isam2Backend:
    """Every frame a keyframe, mono factors, pose and landmark guesses from the VO state
    (`poses` (N, 4, 4), `landmarks` (M, 3)); then 3 extra iterations."""
    backend = Isam2Backend(camera, config)
    for k, (ids, uv) in enumerate(frames):
        # Like a front end would: express the VO state relative to the current estimate.
        delta = np.eye(4) if k == 0 else backend.pose(k - 1) @ np.linalg.inv(poses[k - 1])
        guesses = {int(i): delta[:3, :3] @ landmarks[i] + delta[:3, 3] for i in ids.tolist()}
        backend.add_keyframe(k, delta @ poses[k], ids, uv, landmark_guesses=guesses)
        backend.update()
    backend.optimize_more(3)
    return backend


def real_ba_variants(folder: Path) -> None:
    """Robustness of the incremental monocular BA: the same problem fed every 2nd or 3rd
    frame, in reverse, from a later frame, with a fixed-lag window or other settings; RMSE,
    time and recoveries of each (Cholesky, then QR for the first three)."""
    if not folder.exists():
        print(f"real_ba_variants: skipped ({folder} not present)")
        return
    camera, poses, landmarks, frames = load_kitti00_ba(folder)
    variants: list[tuple[str, slice, dict]] = [
        ("every2", slice(None, None, 2), {}),
        ("every3", slice(None, None, 3), {}),
        ("reversed", slice(None, None, -1), {}),
        ("from25", slice(25, None), {}),
        ("from100", slice(100, None), {}),
        ("odd_frames", slice(1, None, 2), {}),
        ("every2,lag20", slice(None, None, 2), {"fixed_lag": 20}),
        ("every2,skip5", slice(None, None, 2), {"relinearize_skip": 5}),
        ("all,skip5", slice(None), {"relinearize_skip": 5}),
        ("every2,lag20,skip5", slice(None, None, 2), {"fixed_lag": 20, "relinearize_skip": 5}),
        ("every2,3views", slice(None, None, 2), THREE_VIEWS),
        ("every2,qr", slice(None, None, 2), {"factorization": "qr"}),
        ("every3,qr", slice(None, None, 3), {"factorization": "qr"}),
        ("reversed,qr", slice(None, None, -1), {"factorization": "qr"}),
    ]
    for name, part, changes in variants:
        index = list(range(len(frames)))[part]
        sub_frames = [frames[i] for i in index]
        t0 = time.perf_counter()
        try:
            backend = incremental_real_ba(
                camera, poses[index], landmarks, sub_frames, REAL_BA_CONFIG.with_(**changes)
            )
        except RuntimeError as exc:  # a failure is a figure too: print it, run the rest
            print(f"real_ba_failed@{name} = {exc}", flush=True)
            continue
        elapsed = time.perf_counter() - t0
        lids, pts = backend.landmarks()
        points = dict(zip(lids.tolist(), pts, strict=True))
        rmse = reprojection_rmse(camera, backend.poses(), points, sub_frames)
        summary(f"real_ba_rmse_px@{name}", rmse, "px")
        summary(f"real_ba_time_s@{name}", elapsed, "s")
        summary(f"real_ba_recoveries@{name}", backend.stats.recoveries)


def real_ba(folder: Path) -> None:
    """KITTI 00 monocular BA: incremental iSAM2 over frames vs one batch LM."""
    if not folder.exists():
        print(f"real_ba: skipped ({folder} not present)")
        return
    camera, poses, landmarks, frames = load_kitti00_ba(folder)
    init_points = {i: landmarks[i] for i in range(len(landmarks))}
    init_poses = dict(enumerate(poses))
    summary("real_ba_frames", len(frames))
    summary("real_ba_observations", sum(len(ids) for ids, _ in frames))
    summary(
        "real_ba_initial_rmse_px", reprojection_rmse(camera, init_poses, init_points, frames), "px"
    )
    # Incremental: every frame a keyframe, mono factors, landmark guesses from the VO state.
    # The default 50 px gate on new observations: a 10 px one rejected 8,942 observations
    # (7 %) that fit the converged map, because they are judged against the VO guess of the
    # new pose, and left iSAM2 at 0.70 px against batch LM's 0.47.
    t0 = time.perf_counter()
    backend = incremental_real_ba(camera, poses, landmarks, frames, REAL_BA_CONFIG)
    isam_time = time.perf_counter() - t0
    lids, pts = backend.landmarks()
    isam_rmse = reprojection_rmse(
        camera, backend.poses(), dict(zip(lids.tolist(), pts, strict=True)), frames
    )
    summary("real_ba_isam2_time_s", isam_time, "s")
    summary("real_ba_isam2_rmse_px", isam_rmse, "px")
    summary("real_ba_isam2_landmarks", len(lids))
    # Batch: all factors at once, one LM (same robust noise, gauge prior and scale prior).
    K = cal3_s2(camera)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(2.0), gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    )
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(
        gtsam.PriorFactorPose3(
            X(0), pose3_from_matrix(poses[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        )
    )
    dist = float(np.linalg.norm(poses[-1][:3, 3] - poses[0][:3, 3]))
    graph.add(
        gtsam.RangeFactorPose3(
            X(0), X(len(frames) - 1), dist, gtsam.noiseModel.Isotropic.Sigma(1, 1e-3)
        )
    )
    seen: dict[int, int] = {}
    for ids, _ in frames:
        for lid in ids.tolist():
            seen[lid] = seen.get(lid, 0) + 1
    for k, (ids, uv) in enumerate(frames):
        values.insert(X(k), pose3_from_matrix(poses[k]))
        for lid, z in zip(ids.tolist(), uv, strict=True):
            if seen[lid] < 2:
                continue
            graph.add(gtsam.GenericProjectionFactorCal3_S2(z.copy(), noise, X(k), L(lid), K))
    for lid, count in seen.items():
        if count >= 2:
            values.insert(L(lid), gtsam.Point3(*landmarks[lid]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(50)
    t0 = time.perf_counter()
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    batch_time = time.perf_counter() - t0
    b_poses = {k: matrix_from_pose3(result.atPose3(X(k))) for k in range(len(frames))}
    b_points = {lid: np.asarray(result.atPoint3(L(lid))) for lid, c in seen.items() if c >= 2}
    summary("real_ba_batch_time_s", batch_time, "s")
    summary("real_ba_batch_rmse_px", reprojection_rmse(camera, b_poses, b_points, frames), "px")
