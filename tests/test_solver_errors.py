"""Which GTSAM failures the solver turns into SolverError (numerical ones only), on real GTSAM."""

from __future__ import annotations

import logging

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from vslam.backend import BackendConfig, Isam2Backend, SolverError
from vslam.backend.graph import indeterminate_variable, isam2_params
from vslam.backend.solver import Solver
from vslam.synthetic import Scene, circle_scene

_NOISE = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)


def _solver(fixed_lag: int | None, qr: bool = False) -> Solver:
    config = BackendConfig(factorization="qr" if qr else "cholesky")
    return Solver(lambda: isam2_params(config, 1, qr), fixed_lag)


def _stamps(*keys: int) -> dict[int, float]:
    return {k: 0.0 for k in keys}


def _anchored(solver: Solver) -> None:
    """Put pose X(0) with a prior into `solver`."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), _NOISE))
    values.insert(X(0), gtsam.Pose3())
    solver.update(graph, values, [], stamps=_stamps(X(0)))


def _indeterminate_error() -> RuntimeError:
    """The RuntimeError GTSAM raises for an indeterminate system (X(0), X(1) with no prior)."""
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(), _NOISE))
    values.insert(X(0), gtsam.Pose3())
    values.insert(X(1), gtsam.Pose3())
    with pytest.raises(RuntimeError) as info:
        isam.update(graph, values)
    return info.value


@pytest.mark.parametrize("fixed_lag", [None, 5])
@pytest.mark.parametrize("qr", [False, True])
def test_indeterminate_system_is_a_solver_error_naming_the_variable(
    fixed_lag: int | None, qr: bool
) -> None:
    solver = _solver(fixed_lag, qr)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(), _NOISE))
    values.insert(X(0), gtsam.Pose3())
    values.insert(X(1), gtsam.Pose3())
    with pytest.raises(SolverError) as info:
        solver.update(graph, values, [], stamps=_stamps(X(0), X(1)))
    assert info.value.key in (X(0), X(1))


@pytest.mark.parametrize("fixed_lag", [None, 5])
def test_duplicate_key_raises_as_gtsam_error_not_solver_error(fixed_lag: int | None) -> None:
    solver = _solver(fixed_lag)
    _anchored(solver)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3())  # X(0) is already in the solver
    with pytest.raises(RuntimeError, match='key "x0", key already exists') as info:
        solver.update(gtsam.NonlinearFactorGraph(), values, [], stamps=_stamps(X(0)))
    assert not isinstance(info.value, SolverError)


@pytest.mark.parametrize("fixed_lag", [None, 5])
def test_factor_on_a_missing_key_raises_as_gtsam_error_not_solver_error(
    fixed_lag: int | None,
) -> None:
    solver = _solver(fixed_lag)
    _anchored(solver)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(), _NOISE))  # X(1): no value
    with pytest.raises(RuntimeError, match='key "x1", which does not exist') as info:
        solver.update(graph, gtsam.Values(), [], stamps={})
    assert not isinstance(info.value, SolverError)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return circle_scene(6, 300, seed=5)


def _started(scene: Scene) -> Isam2Backend:
    backend = Isam2Backend(scene.camera, BackendConfig(mode="stereo"))
    for k in range(2):
        obs = scene.frames[k]
        backend.add_keyframe(k, scene.world_from_cam[k], obs.landmark_ids, obs.stereo)
        backend.update()
    obs = scene.frames[2]
    backend.add_keyframe(2, scene.world_from_cam[2], obs.landmark_ids, obs.stereo)
    return backend


def test_bookkeeping_bug_in_an_update_is_not_repaired_by_a_rebuild(
    scene: Scene, caplog: pytest.LogCaptureFixture
) -> None:
    # A defect of the back end's bookkeeping, made by hand: the staged update re-adds a pose
    # the solver holds. It must raise as GTSAM's error; before, it came out as SolverError and
    # recovery.rebuild "repaired" it (dropping factors, adding priors).
    backend = _started(scene)
    backend._staged.values.insert(X(0), gtsam.Pose3(scene.world_from_cam[0]))
    with caplog.at_level(logging.INFO, logger="vslam.backend"):
        with pytest.raises(RuntimeError, match="already exists") as info:
            backend.update()
    assert not isinstance(info.value, SolverError)
    assert not [r for r in caplog.records if "rebuil" in r.getMessage()]


def test_factor_on_a_missing_key_in_an_update_is_not_repaired_by_a_rebuild(
    scene: Scene, caplog: pytest.LogCaptureFixture
) -> None:
    backend = _started(scene)
    pose = gtsam.Pose3(scene.world_from_cam[1])
    backend._staged.graph.add(gtsam.PriorFactorPose3(X(99), pose, _NOISE))  # X(99): nowhere
    with caplog.at_level(logging.INFO, logger="vslam.backend"):
        with pytest.raises(RuntimeError, match='key "x99", which does not exist') as info:
            backend.update()
    assert not isinstance(info.value, SolverError)
    assert not [r for r in caplog.records if "rebuil" in r.getMessage()]


def test_indeterminate_variable_reads_gtsams_own_failure() -> None:
    exc = _indeterminate_error()
    assert indeterminate_variable(exc) == X(0)


def test_indeterminate_variable_refuses_other_errors_that_name_a_variable() -> None:
    genuine = str(_indeterminate_error())
    # A message that only looks like it (a prefix, or GTSAM's text with another tail) is not it.
    assert indeterminate_variable(RuntimeError(genuine.split("Thrown")[0])) is None
    assert indeterminate_variable(RuntimeError(genuine + " (again)")) is None
    assert indeterminate_variable(RuntimeError("near variable 8646911284551352320")) is None
    assert indeterminate_variable(ValueError(genuine)) is None
    # GTSAM's bookkeeping errors.
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3())
    for bad in (
        lambda: values.insert(X(0), gtsam.Pose3()),
        lambda: values.atPose3(X(1)),
        lambda: values.atPoint3(X(0)),
        lambda: gtsam.VectorValues().at(X(0)),
    ):
        with pytest.raises((RuntimeError, IndexError)) as info:
            bad()
        assert indeterminate_variable(info.value) is None


def test_indeterminate_variable_names_a_variable_that_is_no_symbol() -> None:
    # GTSAM formats keys that are no symbol as plain numbers: the text must still match.
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.BetweenFactorPoint3(7, 8, np.zeros(3), gtsam.noiseModel.Unit.Create(3)))
    values.insert(7, np.zeros(3))
    values.insert(8, np.zeros(3))
    with pytest.raises(RuntimeError) as info:
        isam.update(graph, values)
    assert indeterminate_variable(info.value) in (7, 8)


def test_fixed_lag_optimize_more_before_the_update_of_staged_landmarks(
    scene: Scene, caplog: pytest.LogCaptureFixture
) -> None:
    # optimize_more between add_keyframe and update() gave GTSAM the window stamps of landmarks
    # that were only staged, which it refuses (timestamp supplied for key 'l4', but no value
    # exists); the rebuild hid that until the solver let GTSAM's own errors through.
    backend = Isam2Backend(scene.camera, BackendConfig(mode="stereo", fixed_lag=3))
    for k in range(2):
        obs = scene.frames[2 * k]
        backend.add_keyframe(2 * k, scene.world_from_cam[2 * k], obs.landmark_ids, obs.stereo)
        if k == 0:
            backend.update()
    staged_only = set(scene.frames[2].landmark_ids.tolist()) - set(
        scene.frames[0].landmark_ids.tolist()
    )
    assert staged_only  # the second keyframe brings landmarks the solver does not hold yet
    with caplog.at_level(logging.INFO, logger="vslam.backend"):
        backend.optimize_more(1)
        report = backend.update()
    assert not report.recovered
    assert not [r for r in caplog.records if "rebuil" in r.getMessage()]
    ids, _ = backend.landmarks()
    assert staged_only & set(ids.tolist())
