"""Which GTSAM failures the solver turns into SolverError (numerical ones only), on real GTSAM."""

from __future__ import annotations

import logging

import pytest

from vslam.backend import BackendConfig, Isam2Backend
from vslam.synthetic import Scene, circle_scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    return circle_scene(6, 300, seed=5)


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
