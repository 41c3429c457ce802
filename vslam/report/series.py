"""What the report's pictures show, computed with numpy only: the estimate aligned to the ground
truth, per-frame translation and rotation errors, the plane seen from above, and the run's
events (keyframes, loops, relocalisations, lost frames) as frame indices."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam.eval.align import align_trajectory
from vslam.types import FloatArray

#: Axis names of a world frame, for the labels of the view from above.
AXES = ("x", "y", "z")


@dataclass(frozen=True)
class RunSeries:
    """One run's per-frame data, ready to draw.

    Attributes:
        frames: (N,) int64 frame index of every posed frame.
        timestamps: (N,) seconds.
        positions: (N, 3) metres: the estimate, aligned to the ground truth (SE(3)) when there
            is one, else as estimated.
        gt_positions: (N, 3) metres, ground truth of the same frames, or None.
        trans_err_m: (N,) metres, |aligned estimate - ground truth| per frame, or None.
        rot_err_deg: (N,) degrees, angle of R_gt^T R_aligned per frame, or None.
        keyframe_rows: (K,) rows of the keyframes.
        loops: (query_frame, match_frame) frame indices of each loop closure.
        relocalised: frame indices where tracking was found again.
        lost: frame indices where tracking was lost.
        align: the alignment mode used ("se3", "sim3", "none"); "none" without ground truth.
    """

    frames: NDArray[np.int64]
    timestamps: FloatArray
    positions: FloatArray
    gt_positions: FloatArray | None = None
    trans_err_m: FloatArray | None = None
    rot_err_deg: FloatArray | None = None
    keyframe_rows: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    loops: tuple[tuple[int, int], ...] = ()
    relocalised: tuple[int, ...] = ()
    lost: tuple[int, ...] = ()
    align: str = "none"
    up_axis: int | None = None

    @property
    def has_groundtruth(self) -> bool:
        return self.gt_positions is not None

    def top_axes(self) -> tuple[int, int]:
        """The two world axes of the view from above: all but `up_axis` (the world axis the
        cameras' image rows point along), else all but the one of least extent (of the ground
        truth when there is one)."""
        if self.up_axis is not None:
            a, b = (i for i in range(3) if i != self.up_axis)
            return a, b
        pts = self.gt_positions if self.gt_positions is not None else self.positions
        extent = np.ptp(pts, axis=0) if len(pts) else np.ones(3)
        keep = sorted(int(i) for i in np.argsort(extent)[1:])
        return keep[0], keep[1]

    def rows_of(self, frames: tuple[int, ...] | list[int]) -> NDArray[np.int64]:
        """Rows of the given frame indices (frames without a pose left out)."""
        pos = {int(f): i for i, f in enumerate(self.frames.tolist())}
        return np.array([pos[f] for f in frames if f in pos], dtype=np.int64)


def rotation_errors_deg(est: FloatArray, gt: FloatArray) -> FloatArray:
    """(N,) degrees: the angle of gt_i^T est_i's rotation, for (N, 4, 4) or (N, 3, 3) poses."""
    rel = np.einsum("nji,njk->nik", gt[:, :3, :3], est[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def aligned_errors(
    est: FloatArray, gt: FloatArray, mode: str = "se3"
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(aligned (N, 4, 4), translation errors (N,) m, rotation errors (N,) deg) of `est`
    against the associated `gt`, after `vslam.eval.align.align_trajectory` in `mode`."""
    aligned, _, _ = align_trajectory(est, gt, mode)  # type: ignore[arg-type]
    trans = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    return aligned, trans, rotation_errors_deg(aligned, gt)


def run_series(
    world_from_cam: FloatArray,
    timestamps: FloatArray,
    frame_indices: NDArray[np.int64],
    keyframe_rows: NDArray[np.int64],
    groundtruth: FloatArray | None = None,
    summary: dict[str, Any] | None = None,
    align: str = "se3",
) -> RunSeries:
    """The series of a run.

    Args:
        world_from_cam: (N, 4, 4) estimated poses of the posed frames.
        timestamps: (N,) seconds. frame_indices: (N,) frame index of each row.
        keyframe_rows: (K,) rows of the keyframes.
        groundtruth: (N, 4, 4) ground truth of the same rows, or None (then no errors).
        summary: summary.json's dict, for `loops`, `relocalization` and `lost_frames`.
        align: how the estimate is aligned to the ground truth ("se3", "sim3", "none").
    """
    summary = summary or {}
    poses = np.asarray(world_from_cam, dtype=np.float64)
    gt_pos = trans = rot = None
    aligned = poses
    positions = poses[:, :3, 3]
    used = "none"
    if groundtruth is not None and len(poses) >= 3:
        gt = np.asarray(groundtruth, dtype=np.float64)
        aligned, trans, rot = aligned_errors(poses, gt, align)
        positions, gt_pos, used = aligned[:, :3, 3], gt[:, :3, 3], align
    loops = tuple(
        (int(lp["query_frame"]), int(lp["match_frame"])) for lp in summary.get("loops") or []
    )
    reloc = summary.get("relocalization") or {}
    rotations = poses[:, :3, :3] if groundtruth is None else aligned[:, :3, :3]
    down = rotations[:, :, 1].mean(axis=0) if len(rotations) else np.zeros(3)
    return RunSeries(
        frames=np.asarray(frame_indices, dtype=np.int64),
        timestamps=np.asarray(timestamps, dtype=np.float64),
        positions=positions,
        gt_positions=gt_pos,
        trans_err_m=trans,
        rot_err_deg=rot,
        keyframe_rows=np.asarray(keyframe_rows, dtype=np.int64),
        loops=loops,
        relocalised=tuple(int(s["frame"]) for s in reloc.get("successes") or []),
        lost=tuple(int(f) for f in summary.get("lost_frames") or []),
        align=used,
        up_axis=int(np.argmax(np.abs(down))) if np.linalg.norm(down) > 0.5 else None,
    )


def length_unit(values_m: FloatArray | None) -> tuple[float, str]:
    """(factor, unit) to show lengths of this size: millimetres below 1 m, else metres."""
    if values_m is None or not len(values_m) or float(np.nanmax(values_m)) < 1.0:
        return 1e3, "mm"
    return 1.0, "m"
