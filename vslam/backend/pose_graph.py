"""Pose3 graph optimisation: the route for large loop corrections (TORO's idea, solved by GTSAM).

A loop that closes metres of drift bends the whole trajectory. Bundle adjustment linearised at
the drifted estimate needs many relinearising steps for that; a graph of keyframe poses tied by
their relative poses (and the loop edge) finds the bent trajectory in a few Levenberg-Marquardt
or Gauss-Newton iterations at a cost that does not depend on the landmarks. Poses are
`world_from_cam`; an edge (a, b) measures `a_from_b` = world_from_a^-1 world_from_b.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from vslam.geometry.gtsam_adapter import matrix_from_pose3, pose3_from_matrix
from vslam.geometry.se3 import check_poses
from vslam.types import FloatArray

# Sigmas (rad, m) of the prior that holds a fixed pose where it is.
_ANCHOR_SIGMA = 1e-6


@dataclass(frozen=True)
class PoseEdge:
    """A relative-pose measurement between poses `a` and `b`.

    Attributes:
        a, b: pose ids.
        a_from_b: (4, 4) world_from_a^-1 world_from_b.
        sigmas: (6,) standard deviations in GTSAM's Pose3 tangent order (rx, ry, rz, tx, ty, tz),
            rad and m, expressed in frame b.
        robust: wrap the noise in a Huber kernel (k = 1.345 sigmas), e.g. for a loop edge that
            might be wrong.
    """

    a: int
    b: int
    a_from_b: FloatArray
    sigmas: FloatArray
    robust: bool = False


@dataclass(frozen=True)
class PoseGraphReport:
    """What one pose-graph optimisation did.

    Attributes:
        poses, edges: sizes of the graph (edges without the anchors).
        iterations: optimiser iterations.
        error_before, error_after: the graph's nonlinear error (half the sum of squared whitened
            residuals, anchors included) at the input poses and at the solution.
        duration_ms: wall time of building and solving, milliseconds.
    """

    poses: int
    edges: int
    iterations: int
    error_before: float
    error_after: float
    duration_ms: float


def checked_sigmas(sigmas: np.ndarray, name: str) -> FloatArray:
    """`sigmas` as a (6,) float64 array of positive finite values (rad, rad, rad, m, m, m).

    Raises:
        ValueError: another shape, or a value that is not positive and finite.
    """
    out = np.asarray(sigmas, dtype=np.float64)
    if out.shape != (6,):
        raise ValueError(f"{name} must be 6 sigmas (rx, ry, rz, tx, ty, tz), got shape {out.shape}")
    if not (np.isfinite(out).all() and (out > 0).all()):
        raise ValueError(f"{name} must be positive and finite (rad, m), got {out.tolist()}")
    return out


def pose3s(matrices: FloatArray) -> list[gtsam.Pose3]:
    """gtsam.Pose3s from (N, 4, 4) rigid matrices, re-orthonormalised in one batched SVD (as
    `pose3_from_matrix` does one at a time)."""
    U, _, Vt = np.linalg.svd(matrices[:, :3, :3])
    flip = np.linalg.det(U @ Vt) < 0
    U[flip, :, -1] *= -1
    R = U @ Vt
    return [
        gtsam.Pose3(gtsam.Rot3(r), gtsam.Point3(*t))
        for r, t in zip(R, matrices[:, :3, 3], strict=True)
    ]


def between_factor(edge: PoseEdge, a_from_b: gtsam.Pose3 | None = None) -> gtsam.BetweenFactorPose3:
    """The BetweenFactorPose3 of `edge` on X(a), X(b) (`a_from_b`: its measurement, converted)."""
    noise: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(edge.sigmas)
    if edge.robust:
        huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
        noise = gtsam.noiseModel.Robust.Create(huber, noise)
    measured = a_from_b if a_from_b is not None else pose3_from_matrix(edge.a_from_b)
    return gtsam.BetweenFactorPose3(X(edge.a), X(edge.b), measured, noise)


def optimize_pose_graph(
    poses: dict[int, np.ndarray],
    edges: Sequence[PoseEdge],
    fixed: Iterable[int],
    method: Literal["lm", "gn"] = "lm",
    max_iterations: int = 100,
) -> tuple[dict[int, FloatArray], PoseGraphReport]:
    """Optimise a Pose3 graph from `poses`: GTSAM BetweenFactorPose3s and an anchor (a tight
    prior at the input pose) on each `fixed` pose.

    Args:
        poses: id -> (4, 4) world_from_cam, the initial estimate.
        edges: relative-pose measurements between ids of `poses`.
        fixed: ids held where they are (at least one: it fixes the gauge).
        method: "lm" (Levenberg-Marquardt) or "gn" (Gauss-Newton).
        max_iterations: optimiser iteration cap.
    Returns:
        id -> optimised (4, 4) world_from_cam, and the report.
    Raises:
        ValueError: a pose that is not a finite rigid transform, an edge or fixed id that is not
            a pose, bad sigmas, no fixed pose, or an unknown method.
    """
    t0 = time.perf_counter()
    if method not in ("lm", "gn"):
        raise ValueError(f"method must be 'lm' or 'gn', got {method!r}")
    anchors = sorted({int(k) for k in fixed})
    if not anchors:
        raise ValueError("optimize_pose_graph needs at least one fixed pose (the gauge)")
    ids = [int(k) for k in poses]
    if not ids:
        raise ValueError("optimize_pose_graph needs poses")
    stacked = check_poses(np.stack([poses[k] for k in poses]), "poses (in the dict's order)", 1e-4)
    initial = gtsam.Values()
    for k, pose in zip(ids, pose3s(stacked), strict=True):
        initial.insert(X(k), pose)
    known = set(ids)
    graph = gtsam.NonlinearFactorGraph()
    for k in anchors:
        if k not in known:
            raise ValueError(f"fixed pose {k} is not among the poses")
        anchor = gtsam.noiseModel.Isotropic.Sigma(6, _ANCHOR_SIGMA)
        graph.add(gtsam.PriorFactorPose3(X(k), initial.atPose3(X(k)), anchor))
    for i, edge in enumerate(edges):
        if edge.a not in known or edge.b not in known:
            raise ValueError(f"edge {i} ({edge.a}, {edge.b}) names a pose that is not given")
        checked_sigmas(edge.sigmas, f"edge {i} sigmas")
    if edges:
        rel = np.stack([np.asarray(e.a_from_b, dtype=np.float64) for e in edges])
        measured = pose3s(check_poses(rel, "edges' a_from_b (in edge order)", 1e-4))
        for edge, m in zip(edges, measured, strict=True):
            graph.add(between_factor(edge, m))
    error_before = graph.error(initial)
    if method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        optimizer: gtsam.NonlinearOptimizer = gtsam.LevenbergMarquardtOptimizer(
            graph, initial, params
        )
    else:
        gn = gtsam.GaussNewtonParams()
        gn.setMaxIterations(max_iterations)
        optimizer = gtsam.GaussNewtonOptimizer(graph, initial, gn)
    result = optimizer.optimize()
    out = {int(k): matrix_from_pose3(result.atPose3(X(int(k)))) for k in poses}
    report = PoseGraphReport(
        poses=len(poses),
        edges=len(edges),
        iterations=int(optimizer.iterations()),
        error_before=float(error_before),
        error_after=float(graph.error(result)),
        duration_ms=(time.perf_counter() - t0) * 1e3,
    )
    return out, report
