"""Trajectory error metrics: ATE, RPE, KITTI segment drift and endpoint drift.

All trajectories are (N, 4, 4) float64 `world_from_cam` poses with translations in metres;
estimate and ground truth are associated frame by frame (same N, row i = same instant).
Rotational errors are reported in degrees, translational errors in metres unless noted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from vslam.eval.align import (
    TRAJECTORY_ATOL,
    AlignMode,
    align_trajectory,
    check_trajectory_pair,
)
from vslam.geometry.se3 import check_poses, invert_se3, rotation_angle
from vslam.types import FloatArray

RpeUnit = Literal["frames", "metres"]

KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
MIN_FALLBACK_PATH_M = 1.0


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error (translational, after alignment).

    rmse, mean, median, max: metres. scale: alignment scale (1.0 unless mode "sim3").
    errors: (N,) per-frame position errors in metres. alignment: (4, 4) gt_from_est
    similarity [[s R, t], [0, 1]]. mode: the alignment mode used.
    """

    rmse: float
    mean: float
    median: float
    max: float
    scale: float
    errors: FloatArray
    alignment: FloatArray
    mode: str


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over pose pairs (i, j).

    trans_rmse, trans_mean: metres. rot_rmse, rot_mean: degrees. count: number of pairs
    (0 when none fit; the statistics are then NaN). trans_errors, rot_errors: (count,) per-pair
    errors (metres, degrees). delta/unit: the pair separation requested.
    """

    trans_rmse: float
    rot_rmse: float
    trans_mean: float
    rot_mean: float
    count: int
    delta: float
    unit: str
    trans_errors: FloatArray
    rot_errors: FloatArray


@dataclass(frozen=True)
class KittiLengthStats:
    """KITTI drift of the segments of one length (metres): mean % and deg/m, segment count."""

    length: float
    trans_pct: float
    rot_deg_per_m: float
    num_segments: int


@dataclass(frozen=True)
class KittiDriftResult:
    """KITTI odometry devkit segment drift.

    trans_pct: mean translational error in % of segment length over all segments.
    rot_deg_per_m: mean rotational error in degrees per metre over all segments.
    num_segments: total number of segments (0 => statistics are NaN).
    lengths_used: segment lengths (metres) evaluated; differs from the requested lengths when
        `fallback` is True (ground-truth path shorter than the smallest requested length).
    per_length: one entry per length in `lengths_used`.
    path_length_m: ground-truth path length in metres.
    """

    trans_pct: float
    rot_deg_per_m: float
    num_segments: int
    lengths_used: tuple[float, ...]
    fallback: bool
    per_length: tuple[KittiLengthStats, ...]
    path_length_m: float


@dataclass(frozen=True)
class EndpointDriftResult:
    """Final-pose error after anchoring the first estimated pose on the first GT pose.

    error_m: final position error (metres). error_pct: error_m in % of the GT path length
    (NaN for a zero-length path). rot_error_deg: final orientation error (degrees).
    path_length_m: GT path length (metres). scale: scale applied (1.0 unless mode "sim3").
    """

    error_m: float
    error_pct: float
    rot_error_deg: float
    path_length_m: float
    scale: float
    mode: str


def _cumulative_distance(poses: FloatArray) -> FloatArray:
    """(N,) path length (metres) travelled from pose 0 up to each pose."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def path_length(poses: np.ndarray) -> float:
    """Total path length in metres of an (N, 4, 4) trajectory (sum of position steps)."""
    T = check_poses(poses, "poses", atol=TRAJECTORY_ATOL)
    if len(T) < 2:
        return 0.0
    return float(_cumulative_distance(T)[-1])


def _rotation_angles_deg(R: FloatArray) -> FloatArray:
    """(M,) rotation angles in degrees of (M, 3, 3) rotations."""
    return np.degrees(np.array([rotation_angle(r) for r in R], dtype=np.float64))


def _relative_errors(
    est: FloatArray, gt: FloatArray, i: np.ndarray, j: np.ndarray
) -> tuple[FloatArray, FloatArray]:
    """Per-pair (translation m, rotation deg) of E = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j)."""
    rel_gt = invert_se3(gt[i]) @ gt[j]
    rel_est = invert_se3(est[i]) @ est[j]
    E = invert_se3(rel_gt) @ rel_est
    return np.linalg.norm(E[:, :3, 3], axis=1), _rotation_angles_deg(E[:, :3, :3])


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _mean(x: FloatArray) -> float:
    return float(np.mean(x)) if x.size else math.nan


def ate(est: np.ndarray, gt: np.ndarray, mode: AlignMode = "se3") -> AteResult:
    """Absolute trajectory error of positions after alignment.

    Args:
        est: (N, 4, 4) estimated world_from_cam poses.
        gt: (N, 4, 4) ground-truth world_from_cam poses, associated frame by frame.
        mode: alignment, "se3" | "sim3" | "none" (see `align_trajectory`).

    Raises:
        ValueError: mismatched lengths, N < 3, malformed poses, degenerate positions.
    """
    aligned, gt_from_est, scale = align_trajectory(est, gt, mode)
    gt_arr = np.asarray(gt, dtype=np.float64)
    errors = np.linalg.norm(aligned[:, :3, 3] - gt_arr[:, :3, 3], axis=1)
    return AteResult(
        rmse=_rms(errors),
        mean=float(errors.mean()),
        median=float(np.median(errors)),
        max=float(errors.max()),
        scale=float(scale),
        errors=errors,
        alignment=gt_from_est,
        mode=mode,
    )


def rpe(est: np.ndarray, gt: np.ndarray, delta: float = 1, unit: RpeUnit = "frames") -> RpeResult:
    """Relative pose error E = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j) over pose pairs (i, j).

    No alignment is needed (the error is invariant to a rigid change of world frame), but a
    scale error of the estimate shows up in the translational part.

    Args:
        est: (N, 4, 4) estimated world_from_cam poses.
        gt: (N, 4, 4) ground-truth world_from_cam poses, associated frame by frame.
        delta: pair separation; an integer >= 1 and < N for unit "frames" (j = i + delta), a
            positive distance in metres for unit "metres".
        unit: "frames", or "metres": for every i, j is the first frame whose ground-truth path
            distance from i is >= delta (all overlapping pairs; frames too close to the end
            have no partner; count 0 and NaN statistics if no pair fits).

    Raises:
        ValueError: bad delta / unit, mismatched lengths, N < 3, malformed poses.
    """
    est_arr, gt_arr = check_trajectory_pair(est, gt)
    n = len(est_arr)
    if unit == "frames":
        if isinstance(delta, bool) or int(delta) != delta or not 1 <= delta < n:
            raise ValueError(
                f"delta in frames must be an integer in [1, {n - 1}] for {n} poses, got {delta}"
            )
        step = int(delta)
        i = np.arange(n - step)
        j = i + step
    elif unit == "metres":
        if not (math.isfinite(delta) and delta > 0):
            raise ValueError(f"delta in metres must be positive and finite, got {delta}")
        dist = _cumulative_distance(gt_arr)
        j_all = np.searchsorted(dist, dist + delta * (1.0 - 1e-12), side="left")
        i = np.flatnonzero(j_all < n)
        j = j_all[i]
    else:
        raise ValueError(f"unit must be 'frames' or 'metres', got {unit!r}")
    t_err, r_err = _relative_errors(est_arr, gt_arr, i, j)
    return RpeResult(
        trans_rmse=_rms(t_err),
        rot_rmse=_rms(r_err),
        trans_mean=_mean(t_err),
        rot_mean=_mean(r_err),
        count=int(len(i)),
        delta=float(delta),
        unit=unit,
        trans_errors=t_err,
        rot_errors=r_err,
    )


def _fallback_lengths(total: float) -> tuple[float, ...]:
    """8 segment lengths at 10 %, 20 %, ..., 80 % of `total` metres, rounded to 2 sig. digits."""
    digits = max(0, 1 - math.floor(math.log10(0.1 * total)))
    return tuple(round(total * k / 10.0, digits) for k in range(1, 9))


def kitti_drift(
    est: np.ndarray,
    gt: np.ndarray,
    lengths: tuple[float, ...] = KITTI_LENGTHS,
    step: int = 10,
) -> KittiDriftResult:
    """KITTI odometry devkit segment drift (evaluate_odometry.cpp, `calcSequenceErrors`).

    For every first frame f = 0, step, 2 step, ... and every length L, the last frame l is the
    first frame whose ground-truth path distance from f exceeds L (devkit: dist[l] > dist[f] + L;
    the segment is skipped when none does). With E = (est_f^-1 est_l)^-1 (gt_f^-1 gt_l):
    translational error = ||t_E|| / L * 100 (%), rotational error = angle(R_E) / L (deg/m).
    Averages are taken over all segments of all lengths, as in the devkit.

    When the ground-truth path is no longer than the smallest requested length, lengths of
    10 %, 20 %, ..., 80 % of the path (rounded to 2 significant digits) are used instead and
    `fallback` is set; if the path is then shorter than 1 m, no segment is evaluated
    (num_segments = 0, NaN statistics, empty `lengths_used`). No alignment is applied.

    Args:
        est: (N, 4, 4) estimated world_from_cam poses.
        gt: (N, 4, 4) ground-truth world_from_cam poses, associated frame by frame.
        lengths: segment lengths in metres (positive).
        step: first-frame stride in frames (devkit: 10).

    Raises:
        ValueError: bad lengths / step, mismatched lengths, N < 3, malformed poses.
    """
    est_arr, gt_arr = check_trajectory_pair(est, gt)
    req = tuple(float(x) for x in lengths)
    if not req or not all(math.isfinite(x) and x > 0 for x in req):
        raise ValueError(f"lengths must be a non-empty sequence of positive metres, got {lengths}")
    if isinstance(step, bool) or int(step) != step or step < 1:
        raise ValueError(f"step must be a positive integer number of frames, got {step}")
    dist = _cumulative_distance(gt_arr)
    total = float(dist[-1])
    fallback = total <= min(req)
    if fallback:
        used = _fallback_lengths(total) if total >= MIN_FALLBACK_PATH_M else ()
    else:
        used = req

    n = len(gt_arr)
    first = np.arange(0, n, int(step))
    per_length: list[KittiLengthStats] = []
    all_t: list[FloatArray] = []
    all_r: list[FloatArray] = []
    for length in used:
        last = np.searchsorted(dist, dist[first] + length, side="right")
        ok = last < n
        f, l = first[ok], last[ok]
        t_err, r_err = _relative_errors(est_arr, gt_arr, f, l)
        t_pct = t_err / length * 100.0
        r_dpm = r_err / length
        all_t.append(t_pct)
        all_r.append(r_dpm)
        per_length.append(
            KittiLengthStats(
                length=float(length),
                trans_pct=_mean(t_pct),
                rot_deg_per_m=_mean(r_dpm),
                num_segments=int(ok.sum()),
            )
        )
    t_all = np.concatenate(all_t) if all_t else np.zeros(0)
    r_all = np.concatenate(all_r) if all_r else np.zeros(0)
    return KittiDriftResult(
        trans_pct=_mean(t_all),
        rot_deg_per_m=_mean(r_all),
        num_segments=int(t_all.size),
        lengths_used=tuple(float(x) for x in used),
        fallback=bool(fallback),
        per_length=tuple(per_length),
        path_length_m=total,
    )


def endpoint_drift(est: np.ndarray, gt: np.ndarray, mode: AlignMode = "se3") -> EndpointDriftResult:
    """Final pose error after aligning only the first pose (est_0 onto gt_0).

    Modes: "se3" anchors est_0 on gt_0 rigidly; "sim3" additionally scales the estimate about
    its first position by path_length(gt) / path_length(est); "none" compares raw poses.

    Args:
        est: (N, 4, 4) estimated world_from_cam poses.
        gt: (N, 4, 4) ground-truth world_from_cam poses, associated frame by frame.
        mode: "se3" | "sim3" | "none".

    Raises:
        ValueError: unknown mode, mismatched lengths, N < 3, malformed poses, or mode "sim3"
            with a zero-length estimated path.
    """
    est_arr, gt_arr = check_trajectory_pair(est, gt)
    gt_len = float(_cumulative_distance(gt_arr)[-1])
    scale = 1.0
    if mode == "none":
        final = est_arr[-1]
    elif mode in ("se3", "sim3"):
        rel = invert_se3(est_arr[0]) @ est_arr[-1]  # est_0 from est_last
        if mode == "sim3":
            est_len = float(_cumulative_distance(est_arr)[-1])
            if est_len <= 0.0:
                raise ValueError("degenerate estimate: zero path length, cannot estimate scale")
            scale = gt_len / est_len
            rel = rel.copy()
            rel[:3, 3] *= scale
        final = gt_arr[0] @ rel
    else:
        raise ValueError(f"mode must be one of ('se3', 'sim3', 'none'), got {mode!r}")
    err = float(np.linalg.norm(final[:3, 3] - gt_arr[-1, :3, 3]))
    rot = math.degrees(rotation_angle(gt_arr[-1, :3, :3].T @ final[:3, :3]))
    return EndpointDriftResult(
        error_m=err,
        error_pct=err / gt_len * 100.0 if gt_len > 0 else math.nan,
        rot_error_deg=rot,
        path_length_m=gt_len,
        scale=float(scale),
        mode=mode,
    )


def _jf(x: float) -> float | None:
    """JSON-safe float: non-finite values become None (JSON has no NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _rpe_dict(r: RpeResult) -> dict[str, Any]:
    return {
        "delta": _jf(r.delta),
        "unit": r.unit,
        "count": r.count,
        "trans_rmse_m": _jf(r.trans_rmse),
        "trans_mean_m": _jf(r.trans_mean),
        "rot_rmse_deg": _jf(r.rot_rmse),
        "rot_mean_deg": _jf(r.rot_mean),
    }


def evaluate(est: np.ndarray, gt: np.ndarray, mode: AlignMode = "se3") -> dict[str, Any]:
    """JSON-ready summary of all metrics (plain floats / ints / str / lists, NaN -> None).

    Keys: num_poses, align_mode, path_length_m (GT), est_path_length_m, ate, rpe_frames
    (delta 1 frame), rpe_metres (delta 1 m), kitti (default lengths, step 10), endpoint.
    Raises ValueError on invalid input (see `ate`).
    """
    est_arr, gt_arr = check_trajectory_pair(est, gt)
    a = ate(est_arr, gt_arr, mode)
    r_frames = rpe(est_arr, gt_arr, delta=1, unit="frames")
    r_metres = rpe(est_arr, gt_arr, delta=1.0, unit="metres")
    k = kitti_drift(est_arr, gt_arr)
    e = endpoint_drift(est_arr, gt_arr, mode)
    return {
        "num_poses": len(est_arr),
        "align_mode": mode,
        "path_length_m": _jf(path_length(gt_arr)),
        "est_path_length_m": _jf(path_length(est_arr)),
        "ate": {
            "rmse_m": _jf(a.rmse),
            "mean_m": _jf(a.mean),
            "median_m": _jf(a.median),
            "max_m": _jf(a.max),
            "scale": _jf(a.scale),
            "alignment": [[float(v) for v in row] for row in a.alignment],
        },
        "rpe_frames": _rpe_dict(r_frames),
        "rpe_metres": _rpe_dict(r_metres),
        "kitti": {
            "trans_pct": _jf(k.trans_pct),
            "rot_deg_per_m": _jf(k.rot_deg_per_m),
            "num_segments": k.num_segments,
            "lengths_used": [float(x) for x in k.lengths_used],
            "fallback": k.fallback,
            "per_length": [
                {
                    "length_m": _jf(p.length),
                    "trans_pct": _jf(p.trans_pct),
                    "rot_deg_per_m": _jf(p.rot_deg_per_m),
                    "num_segments": p.num_segments,
                }
                for p in k.per_length
            ],
        },
        "endpoint": {
            "error_m": _jf(e.error_m),
            "error_pct": _jf(e.error_pct),
            "rot_error_deg": _jf(e.rot_error_deg),
            "scale": _jf(e.scale),
        },
    }
