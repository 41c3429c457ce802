"""Batch Levenberg-Marquardt on a factor graph: the reference the incremental solver must match."""

from __future__ import annotations

import gtsam


def batch_optimize(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-10,
    absolute_error_tol: float = 1e-10,
) -> gtsam.Values:
    """Optimise `graph` from `initial` with GTSAM's Levenberg-Marquardt; returns the solution."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    params.setAbsoluteErrorTol(absolute_error_tol)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
