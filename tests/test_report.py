"""The run report (vslam.report): every picture decoded and looked at, and report.html.

Drawn from a made-up run (a noisy circle with keyframes, a loop closure, a relocalisation and
lost frames) so that every mark has something to show; the report of a real run is looked at
in test_cli.py (`vslam run` and `vslam eval --plot`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from picture_helpers import assert_picture, colour_pixels, decode_png
from scipy.spatial.transform import Rotation

from vslam.geometry.se3 import make_se3
from vslam.report import REPORT_FILES, run_series, write_report
from vslam.report.series import rotation_errors_deg

N = 60


def circle(n: int = N, radius: float = 3.0) -> np.ndarray:
    """(n, 4, 4) camera poses on a horizontal circle (y down), looking along the path."""
    poses = np.empty((n, 4, 4))
    for i, a in enumerate(np.linspace(0.0, 1.5 * np.pi, n)):
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        poses[i] = make_se3(R, np.array([radius * c, 0.2 * np.sin(3 * a), radius * s]))
    return poses


@pytest.fixture(scope="module")
def run() -> dict:
    rng = np.random.default_rng(7)
    gt = circle()
    est = gt.copy()
    est[:, :3, 3] += rng.normal(0.0, 0.02, (N, 3))  # 2 cm of noise
    for pose in est:  # and about 0.5 degrees
        pose[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, 0.005, 3)).as_matrix() @ pose[:3, :3]
    summary = {
        "sequence": "/data/<b>circle</b>",
        "frames": N,
        "keyframes": 12,
        "landmarks": 1000,
        "lost_frames": [30, 31],
        "run_fps": 9.5,
        "tracking_fps": 12.0,
        "timings_ms_per_frame": {"detect": 3.0, "track": 5.0, "total": 9.0, "backend": 4.0},
        "loops": [{"query_frame": 55, "match_frame": 2}],
        "relocalization": {"attempts": 3, "successes": [{"frame": 32}], "stayed_lost": []},
    }
    return {"gt": gt, "est": est, "summary": summary}


def test_series_errors_and_top_view(run: dict) -> None:
    series = run_series(
        run["est"], np.arange(N) * 0.1, np.arange(N), np.arange(0, N, 5), run["gt"], {}
    )
    assert series.top_axes() == (0, 2)  # y (down) is looked along
    assert series.trans_err_m is not None and 0.01 < series.trans_err_m.mean() < 0.06
    assert rotation_errors_deg(run["gt"], run["gt"]) == pytest.approx(np.zeros(N), abs=1e-5)


def test_report_pictures_show_the_run(run: dict, tmp_path: Path) -> None:
    ms = list(np.linspace(5.0, 40.0, N))
    written = write_report(
        tmp_path,
        world_from_cam=run["est"],
        timestamps=np.arange(N) * 0.1,
        frame_indices=np.arange(N),
        keyframe_rows=np.arange(0, N, 5),
        summary=run["summary"],
        groundtruth=run["gt"],
        frame_ms=ms,
    )
    assert {p.name for p in written} == set(REPORT_FILES)
    # From above: the estimate, the ground truth in its own colour, keyframes, the loop.
    top = assert_picture(
        tmp_path / "report_trajectory.png", "estimate", "keyframe", "loop", "relocalised"
    )
    assert colour_pixels(top, "groundtruth") > 200, "no ground truth line"
    assert_picture(tmp_path / "report_errors.png", "estimate", "keyframe", "loop")
    assert_picture(tmp_path / "report_stages.png", "estimate", min_pixels=500)
    assert_picture(
        tmp_path / "report_timeline.png", "estimate", "keyframe", "loop", "relocalised", "lost"
    )
    page = (tmp_path / "report.html").read_text()
    for name in REPORT_FILES[1:]:
        assert f'src="{name}"' in page
    assert "&lt;b&gt;circle&lt;/b&gt;" in page and "<b>" not in page  # names are escaped
    assert "55&rarr;2" in page and "1 of 3 attempts" in page


def test_report_without_ground_truth(run: dict, tmp_path: Path) -> None:
    (tmp_path / "report_errors.png").write_bytes(b"stale")  # from an earlier run
    written = write_report(
        tmp_path,
        world_from_cam=run["est"],
        timestamps=np.arange(N) * 0.1,
        frame_indices=np.arange(N),
        keyframe_rows=np.arange(0, N, 5),
        summary={**run["summary"], "loops": []},
    )
    assert "report_errors.png" not in {p.name for p in written}
    assert not (tmp_path / "report_errors.png").exists()
    rgb = decode_png(tmp_path / "report_trajectory.png")
    assert colour_pixels(rgb, "groundtruth") == 0  # no ground truth drawn
    assert_picture(tmp_path / "report_timeline.png", "keyframe", "relocalised", "lost")
    assert "none: no accuracy figures" in (tmp_path / "report.html").read_text()
