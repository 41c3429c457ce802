"""The viewer's error against ground truth (issue 29): ATE in the panel, keyframes coloured by
their error, the ground truth wider than the estimate and a legend; no blank image box before
there is an image. A made-up run loaded from arrays (no pipeline) and headless Chromium."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from viewer_helpers import (  # noqa: F401 (fixture)
    chromium_fixture,
    color_pixels,
    settled_screenshot,
    viewer_page,
)

from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.se3 import make_se3
from vslam.viewer import SlamViewer, ViewerConfig
from vslam.viewer.errors import error_color
from vslam.viewer.points import GROUND_TRUTH_RGB

N = 40
CAMERA = StereoCamera(PinholeCamera(fx=200.0, fy=200.0, cx=160.0, cy=120.0, width=320,
                                    height=240), baseline=0.1)  # fmt: skip


def _run() -> tuple[np.ndarray, np.ndarray]:
    """(estimate, ground truth), (N, 4, 4): a straight 4 m walk, the estimate drifting
    sideways by up to 10 cm towards the end."""
    gt = np.stack([make_se3(np.eye(3), np.array([0.0, 0.0, 0.1 * i])) for i in range(N)])
    est = gt.copy()
    est[:, 0, 3] += 0.1 * (np.arange(N) / (N - 1)) ** 3
    return est, gt


@pytest.fixture
def viewer():  # noqa: ANN201
    est, gt = _run()
    with SlamViewer(ViewerConfig(port=0), camera=CAMERA, start=False) as v:
        v.load_run(np.arange(N), est, np.arange(0, N, 4), np.zeros((0, 3)), groundtruth=gt)
        v.sync()
        yield v


def test_ate_and_keyframe_error_colours(viewer) -> None:  # noqa: ANN001
    errors = viewer._errors
    assert errors.ate_m is not None and 0.005 < errors.ate_m < 0.05
    assert "mm RMSE" in viewer._g_ate.value
    by_error = sorted(errors.keyframe_error_m, key=errors.keyframe_error_m.get)
    best, worst = (viewer.keyframe_handles[k] for k in (by_error[0], by_error[-1]))
    span = 3 * errors.ate_m
    assert tuple(worst.color) == error_color(errors.keyframe_error_m[by_error[-1]], span)
    assert worst.color[0] > best.color[0] and best.color[1] > worst.color[1]  # redder
    assert viewer.ground_truth_handle.line_width > viewer.trajectory_handle.line_width
    assert viewer._scene.image_widget is None  # no image yet: no blank box


def test_browser_shows_ate_legend_and_ground_truth(
    viewer,
    chromium: str,
    tmp_path: Path,  # noqa: ANN001
) -> None:
    with viewer_page(chromium, viewer, tmp_path / "profile") as devtools:
        text = devtools.evaluate("document.body.innerText")
        values = devtools.evaluate(
            "Array.from(document.querySelectorAll('input')).map(i => i.value).join('|')"
        )
        assert "ATE" in text and "Legend" in text and "mm RMSE" in values
        assert "Current left image" not in text
        _, image = settled_screenshot(devtools)
    assert color_pixels(image, GROUND_TRUTH_RGB) > 100, "ground truth not visible"
