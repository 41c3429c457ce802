"""The solvers behind one interface: iSAM2, iSAM2 in a fixed-lag window, and batch LM.

`Solver` is the only place that calls GTSAM's incremental solvers. A failure of GTSAM's
numerics (an indeterminate system, or a QR step no real correction makes) comes out as
`SolverError`, naming the variable when GTSAM does; nothing else is caught here, so a bug in
the back end's own bookkeeping surfaces as itself.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

from vslam.backend.graph import indeterminate_variable

# A Gauss-Newton step larger than this (metres or radians) in any variable is a free direction
# that QR solved (see Solver.check_qr_solution), not a correction.
_QR_MAX_STEP = 1e6


class SolverError(RuntimeError):
    """GTSAM could not solve the update: the linear system is indeterminate.

    Attributes:
        key: the variable GTSAM named (near the indeterminate part), or None.
    """

    def __init__(self, message: str, key: int | None):
        super().__init__(message)
        self.key = key


class Solver:
    """An incremental smoother: full iSAM2, or GTSAM's IncrementalFixedLagSmoother.

    Args:
        make_params: builds the ISAM2Params (called again for every rebuild).
        fixed_lag: window length in keyframe clock units, or None for full smoothing.

    Attributes:
        qr: whether the current parameters factorise with QR (solutions are then checked for
            blow-ups).
    """

    def __init__(self, make_params: Callable[[], gtsam.ISAM2Params], fixed_lag: int | None):
        self._make_params = make_params
        self.fixed_lag = fixed_lag
        self.qr = False
        self._smoother = self._new()

    def _new(self) -> gtsam.ISAM2 | gtsam.IncrementalFixedLagSmoother:
        params = self._make_params()
        self.qr = params.getFactorization() == "QR"
        if self.fixed_lag is None:
            return gtsam.ISAM2(params)
        return gtsam.IncrementalFixedLagSmoother(float(self.fixed_lag), params)

    def reset(self) -> None:
        """Start again from an empty solver (the parameters are built anew)."""
        self._smoother = self._new()

    @property
    def isam2(self) -> gtsam.ISAM2:
        """The underlying ISAM2 (inside the fixed-lag smoother, if any)."""
        s = self._smoother
        return s.getISAM2() if self.fixed_lag is not None else s

    # ----------------------------------------------------------------- updates
    def update(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        removals: list[int],
        *,
        groups: gtsam.KeyGroupMap | None = None,
        no_relinearize: gtsam.KeyList | None = None,
        force_relinearize: bool = False,
        stamps: dict[int, float] | None = None,
    ) -> gtsam.ISAM2Result:
        """One incremental update: add `graph`/`values`, remove the factors in slots `removals`.

        Full smoothing uses `groups` (constrained ordering), `no_relinearize` and
        `force_relinearize`; fixed lag uses `stamps` (key -> keyframe clock).

        Raises:
            SolverError: GTSAM found the system indeterminate (or, with QR, solved a free
                direction).
            RuntimeError: any other failure of GTSAM (a key added twice, a factor on a key
                that is nowhere, a value of the wrong type), as GTSAM raised it.
        """
        try:
            if self.fixed_lag is None:
                result = self._smoother.update(
                    graph,
                    values,
                    removals,
                    groups if groups is not None else gtsam.KeyGroupMap(),
                    no_relinearize,
                    None,
                    force_relinearize,
                )
            else:
                self._smoother.update(graph, values, stamps or {}, removals)
                result = self._smoother.getISAM2Result()
        except RuntimeError as exc:
            # Only the indeterminate system is numerical. A duplicate or missing key, or a value
            # of the wrong type, is a bug in the back end's bookkeeping: no rebuild may hide it.
            key = indeterminate_variable(exc)
            if key is None:
                raise
            raise SolverError(str(exc).strip(), key) from exc
        if self.qr:
            self.check_qr_solution()
        return result

    def check_qr_solution(self) -> None:
        """Back-substitute now, and refuse a step no real correction makes.

        QR does not check pivots while eliminating; back-substitution (run lazily when an
        estimate is asked for) is where a rank-deficient system throws, so it runs here and the
        caller of update() gets the failure, not the caller of pose(). A direction that the
        factors leave free but not exactly so (a group of keyframes cut loose from the map)
        does not throw at all: QR solves it with enormous steps. A step beyond `_QR_MAX_STEP`
        (m or rad) is treated as the indeterminate system it is.
        """
        try:
            delta = self.isam2.getDelta()
        except RuntimeError as exc:
            key = indeterminate_variable(exc)  # as in update(): nothing else is numerical
            if key is None:
                raise
            raise SolverError(str(exc).strip(), key) from exc
        step = np.abs(delta.vector())
        if step.size and not step.max() < _QR_MAX_STEP:
            # Name the variable that moved most, as GTSAM names an indeterminate one.
            worst, largest = None, -1.0
            for key in self.isam2.getLinearizationPoint().keys():
                if delta.exists(key):
                    m = float(np.nan_to_num(np.abs(delta.at(key)), nan=np.inf).max())
                    if m > largest:
                        worst, largest = key, m
            name = gtsam.DefaultKeyFormatter(worst) if worst is not None else "?"
            raise SolverError(
                f"QR solution has a step of {step.max():.3g} (m or rad), largest at {name}: "
                "the system has a free direction",
                worst,
            )

    # ----------------------------------------------------------------- queries
    def exists(self, key: int) -> bool:
        """Whether the solver holds variable `key`."""
        return bool(self.isam2.valueExists(key))

    def pose(self, key: int) -> gtsam.Pose3:
        """The current estimate of pose `key`."""
        return self._smoother.calculateEstimatePose3(key)

    def point(self, key: int) -> np.ndarray:
        """The current estimate (3,) of point `key`, world frame."""
        return np.asarray(self._smoother.calculateEstimatePoint3(key))

    def estimate(self) -> gtsam.Values:
        """The whole current estimate."""
        return self._smoother.calculateEstimate()

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """The solver's factors, by slot (removed slots are null; do not modify)."""
        s = self._smoother
        return s.getFactors() if self.fixed_lag is not None else s.getFactorsUnsafe()

    def factors_copy(self) -> gtsam.NonlinearFactorGraph:
        """A copy of the solver's factors, null slots dropped."""
        src = self.factors()
        out = gtsam.NonlinearFactorGraph()
        for i in range(src.size()):
            if src.exists(i):
                out.push_back(src.at(i))
        return out

    def factor_slots(self) -> gtsam.NonlinearFactorGraph:
        """The ISAM2 factor slots that removals and variable indices refer to."""
        return self.isam2.getFactorsUnsafe()

    def slots_of(self, key: int) -> list[int]:
        """Slots of the factors on variable `key`."""
        return [int(i) for i in self.isam2.getVariableIndex().at(key)]

    def linearization_point(self) -> gtsam.Values:
        return self.isam2.getLinearizationPoint()

    def timestamps(self) -> dict[int, float]:
        """Fixed lag: key -> keyframe clock of every variable in the window."""
        return dict(self._smoother.timestamps().items())

    def marginal_covariance(self, key: int) -> np.ndarray:
        """Marginal covariance of variable `key` in its tangent space."""
        return np.asarray(self._smoother.marginalCovariance(key), dtype=np.float64)


def batch_optimize(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-10,
    absolute_error_tol: float = 1e-10,
) -> gtsam.Values:
    """Optimise `graph` from `initial` with GTSAM's Levenberg-Marquardt; returns the solution.

    The batch reference that the incremental solver must match."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    params.setAbsoluteErrorTol(absolute_error_tol)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
