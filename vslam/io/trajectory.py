"""Trajectory files: TUM, KITTI and EuRoC CSV.

All functions work on (N, 4, 4) float64 `world_from_cam` poses (metres) and (N,) float64
timestamps in seconds. Malformed lines raise TrajectoryFormatError naming file and line.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from vslam.geometry.se3 import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from vslam.io.errors import TrajectoryFormatError
from vslam.types import FloatArray

logger = logging.getLogger(__name__)


EUROC_HEADER = (
    "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"
)


class Trajectory(NamedTuple):
    """A timed trajectory.

    Attributes:
        poses: (N, 4, 4) float64 world_from_cam, metres.
        timestamps: (N,) float64 seconds.
    """

    poses: FloatArray
    timestamps: FloatArray


def nearest_timestamps(
    reference: np.ndarray, queries: np.ndarray
) -> tuple[NDArray[np.int64], FloatArray]:
    """For each query time, the row of `reference` nearest to it, and how far it is.

    Args:
        reference: (N,) seconds, in any order, N >= 1.
        queries: (M,) seconds.
    Returns:
        (M,) int64 rows of `reference` and (M,) float64 absolute time differences, seconds.
    """
    ref = np.asarray(reference, dtype=np.float64).reshape(-1)
    q = np.asarray(queries, dtype=np.float64).reshape(-1)
    if ref.size == 0:
        raise ValueError("nearest_timestamps needs at least one reference timestamp")
    order = np.argsort(ref, kind="stable")
    ts = ref[order]
    idx = np.clip(np.searchsorted(ts, q), 1, max(len(ts) - 1, 1))
    lo = np.clip(idx - 1, 0, len(ts) - 1)
    hi = np.clip(idx, 0, len(ts) - 1)
    best = np.where(np.abs(ts[lo] - q) <= np.abs(ts[hi] - q), lo, hi)
    return order[best].astype(np.int64), np.abs(ts[best] - q)


def _check_poses(poses: np.ndarray) -> FloatArray:
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim == 2 and T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        bad = int(np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))[0])
        raise ValueError(f"pose {bad} has non-finite entries")
    return T


def _check_timestamps(timestamps: np.ndarray, n: int) -> FloatArray:
    t = np.asarray(timestamps, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] != n:
        raise ValueError(f"timestamps must have shape ({n},), got {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError("timestamps contain non-finite values")
    return t


def _prepare(path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


def _read_rows(
    path: str | Path, min_cols: int, max_cols: int | None, sep: str | None
) -> tuple[Path, list[tuple[int, list[str]]]]:
    """Non-comment, non-blank lines split into fields, with 1-based line numbers."""
    p = Path(path)
    if not p.is_file():
        raise TrajectoryFormatError(f"{p}: trajectory file is missing")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryFormatError(f"{p}: cannot read trajectory file ({exc})") from exc
    rows = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if sep is None:  # whitespace, tolerating commas
            fields = line.replace(",", " ").split()
        else:
            fields = [f.strip() for f in line.split(sep)]
        if len(fields) < min_cols or (max_cols is not None and len(fields) > max_cols):
            want = str(min_cols) if max_cols == min_cols else f"at least {min_cols}"
            raise TrajectoryFormatError(
                f"{p} line {lineno}: expected {want} values, got {len(fields)}: {line[:80]!r}"
            )
        rows.append((lineno, fields))
    return p, rows


def _floats(p: Path, lineno: int, fields: list[str]) -> list[float]:
    out = []
    for f in fields:
        try:
            v = float(f)
        except ValueError as exc:
            raise TrajectoryFormatError(f"{p} line {lineno}: cannot parse number {f!r}") from exc
        if not np.isfinite(v):
            raise TrajectoryFormatError(f"{p} line {lineno}: number {f!r} is not finite")
        out.append(v)
    return out


def _pose_from_tq(p: Path, lineno: int, t: list[float], q_xyzw: list[float]) -> FloatArray:
    T = np.eye(4)
    try:
        T[:3, :3] = matrix_from_quat_xyzw(np.asarray(q_xyzw))
    except ValueError as exc:
        raise TrajectoryFormatError(f"{p} line {lineno}: {exc}") from exc
    T[:3, 3] = t
    return T


def write_tum(path: str | Path, poses: np.ndarray, timestamps: np.ndarray) -> None:
    """Write a TUM trajectory: one `t tx ty tz qx qy qz qw` line per pose.

    Args:
        path: output file (parent folders are created).
        poses: (N, 4, 4) float64 world_from_cam, metres.
        timestamps: (N,) float64 seconds.
    """
    T = _check_poses(poses)
    t = _check_timestamps(timestamps, T.shape[0])
    p = _prepare(path)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ti, pose in zip(t, T, strict=True):
        q = quat_xyzw_from_matrix(pose[:3, :3])
        x, y, z = pose[:3, 3]
        lines.append(
            f"{ti:.9f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.12f} {q[1]:.12f} {q[2]:.12f} {q[3]:.12f}"
        )
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    logger.debug("wrote %d TUM poses to %s", T.shape[0], p)


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (`#` comments and blank lines skipped; commas accepted as separators).

    Returns:
        Trajectory(poses (N, 4, 4) world_from_cam, timestamps (N,) seconds).
    """
    p, rows = _read_rows(path, 8, 8, None)
    poses = np.empty((len(rows), 4, 4))
    ts = np.empty(len(rows))
    for i, (lineno, fields) in enumerate(rows):
        v = _floats(p, lineno, fields)
        ts[i] = v[0]
        poses[i] = _pose_from_tq(p, lineno, v[1:4], v[4:8])
    return Trajectory(poses, ts)


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    """Write a KITTI trajectory: 12 numbers per line, the row-major 3x4 top of each pose.

    Args:
        path: output file (parent folders are created).
        poses: (N, 4, 4) float64 world_from_cam, metres.
    """
    T = _check_poses(poses)
    p = _prepare(path)
    lines = [" ".join(f"{v:.12e}" for v in pose[:3, :].reshape(-1)) for pose in T]
    p.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    logger.debug("wrote %d KITTI poses to %s", T.shape[0], p)


def read_kitti(path: str | Path) -> FloatArray:
    """Read a KITTI trajectory (12 numbers per line, row-major 3x4 world_from_cam).

    Returns:
        (N, 4, 4) float64 poses.
    """
    p, rows = _read_rows(path, 12, 12, None)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, (lineno, fields) in enumerate(rows):
        poses[i, :3, :] = np.asarray(_floats(p, lineno, fields)).reshape(3, 4)
    return poses


def write_euroc(path: str | Path, poses: np.ndarray, timestamps: np.ndarray) -> None:
    """Write an EuRoC ASL CSV trajectory (header, then `t_ns,px,py,pz,qw,qx,qy,qz` lines).

    Args:
        path: output file (parent folders are created).
        poses: (N, 4, 4) float64 world_from_cam, metres.
        timestamps: (N,) float64 seconds, written as integer nanoseconds.
    """
    T = _check_poses(poses)
    t = _check_timestamps(timestamps, T.shape[0])
    p = _prepare(path)
    lines = [EUROC_HEADER]
    for ti, pose in zip(t, T, strict=True):
        q = quat_xyzw_from_matrix(pose[:3, :3])
        x, y, z = pose[:3, 3]
        ns = int(round(float(ti) * 1e9))
        lines.append(
            f"{ns:d},{x:.9f},{y:.9f},{z:.9f},{q[3]:.12f},{q[0]:.12f},{q[1]:.12f},{q[2]:.12f}"
        )
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    logger.debug("wrote %d EuRoC poses to %s", T.shape[0], p)


def trajectory_bytes(format: str, poses: np.ndarray, timestamps: np.ndarray) -> bytes:  # noqa: A002
    """The file that `write_tum`, `write_kitti` or `write_euroc` writes, as bytes (`format`:
    "tum", "kitti" or "euroc"; poses (N, 4, 4) world_from_cam, timestamps (N,) seconds)."""
    writers = {
        "tum": lambda p: write_tum(p, poses, timestamps),
        "kitti": lambda p: write_kitti(p, poses),
        "euroc": lambda p: write_euroc(p, poses, timestamps),
    }
    if format not in writers:
        raise ValueError(f"unknown trajectory format {format!r}; choose one of {sorted(writers)}")
    with tempfile.TemporaryDirectory(prefix="vslam-trajectory-") as tmp:
        path = Path(tmp) / f"trajectory.{format}"
        writers[format](path)
        return path.read_bytes()


def read_euroc(path: str | Path) -> Trajectory:
    """Read an EuRoC ASL CSV trajectory, e.g. `state_groundtruth_estimate0/data.csv`.

    Each line is `t_ns, px, py, pz, qw, qx, qy, qz[, extra columns ignored]`.

    Returns:
        Trajectory(poses (N, 4, 4) world_from_sensor, timestamps (N,) seconds).
    """
    p, rows = _read_rows(path, 8, None, ",")
    poses = np.empty((len(rows), 4, 4))
    ts = np.empty(len(rows))
    for i, (lineno, fields) in enumerate(rows):
        try:
            ns = int(fields[0])
        except ValueError:
            ns = round(_floats(p, lineno, fields[:1])[0])
        v = _floats(p, lineno, fields[1:8])
        ts[i] = ns * 1e-9
        poses[i] = _pose_from_tq(p, lineno, v[0:3], [v[4], v[5], v[6], v[3]])
    return Trajectory(poses, ts)
