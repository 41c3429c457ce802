"""The run report: `report.html` and its PNGs, next to a run's other outputs.

`write_report` draws (matplotlib, Agg, `vslam.report.figures`):
    report_trajectory.png   the trajectory from above, against the ground truth when there is
                            one (SE(3) aligned), keyframes, loop closures, relocalisations;
    report_errors.png       translation and rotation error of every frame over time (ground
                            truth only);
    report_stages.png       mean time per frame of every pipeline stage;
    report_timeline.png     processing time per frame, and keyframes, loops, relocalisations
                            and lost frames on the frame axis;
and `report.html`, the summary figures (`summary.json`'s counts, rates, ATE / RPE / drift in
millimetres, loops, relocalisation) above the pictures. `vslam run`, `vslam batch` and the
service's jobs write it through `vslam.outputs.write_outputs`; `vslam eval --plot DIR` writes
the trajectory and error pictures of two trajectory files.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vslam.io.atomic import atomic_write
from vslam.report.series import RunSeries, aligned_errors, run_series
from vslam.types import FloatArray

__all__ = [
    "REPORT_FILES",
    "REPORT_HTML",
    "RunSeries",
    "aligned_errors",
    "run_series",
    "write_eval_plots",
    "write_report",
]

log = logging.getLogger(__name__)

REPORT_HTML = "report.html"
TRAJECTORY_PNG = "report_trajectory.png"
ERRORS_PNG = "report_errors.png"
STAGES_PNG = "report_stages.png"
TIMELINE_PNG = "report_timeline.png"
#: Every file a report may write (errors only with ground truth).
REPORT_FILES = (REPORT_HTML, TRAJECTORY_PNG, ERRORS_PNG, STAGES_PNG, TIMELINE_PNG)


def write_report(
    out: Path,
    *,
    world_from_cam: FloatArray,
    timestamps: FloatArray,
    frame_indices: NDArray[np.int64],
    keyframe_rows: NDArray[np.int64],
    summary: dict[str, Any],
    groundtruth: FloatArray | None = None,
    frame_ms: Sequence[float] | None = None,
    title: str | None = None,
) -> list[Path]:
    """Draw the report of a run into `out`; returns the files written (HTML last).

    Args:
        world_from_cam: (N, 4, 4) poses of the posed frames; timestamps (N,) s;
            frame_indices (N,) frame index of each row; keyframe_rows (K,) rows.
        summary: the run's summary dict (what summary.json holds).
        groundtruth: (N, 4, 4) ground truth of the same rows, or None.
        frame_ms: processing time of every processed frame, ms (`RealtimeStats.latency_ms`),
            in processing order; None leaves the time curve out of the timeline.
        title: the page's heading (default: the summary's sequence).
    """
    from vslam.report import figures
    from vslam.report.page import report_html

    started = time.perf_counter()
    series = run_series(
        world_from_cam, timestamps, frame_indices, keyframe_rows, groundtruth, summary
    )
    written = [figures.trajectory_figure(series, out / TRAJECTORY_PNG)]
    pictures = [(TRAJECTORY_PNG, "Trajectory from above")]
    (out / ERRORS_PNG).unlink(missing_ok=True)
    if series.has_groundtruth:
        written.append(figures.error_figure(series, out / ERRORS_PNG))
        pictures.append((ERRORS_PNG, "Translation and rotation error over time"))
    timings = summary.get("timings_ms_per_frame") or {}
    written.append(figures.stages_figure(timings, out / STAGES_PNG))
    pictures.append((STAGES_PNG, "Time per frame by stage"))
    written.append(figures.timeline_figure(series, frame_ms, out / TIMELINE_PNG))
    pictures.append((TIMELINE_PNG, "Keyframes, loop closures and relocalisations over the frames"))
    name = title or Path(str(summary.get("sequence") or out.name)).name
    page = report_html(f"vslam run: {name}", summary, pictures)
    atomic_write(out / REPORT_HTML, lambda p: p.write_text(page, encoding="utf-8"))
    written.append(out / REPORT_HTML)
    log.info("report written to %s in %.2f s", out, time.perf_counter() - started)
    return written


def write_eval_plots(
    out: Path,
    est: FloatArray,
    gt: FloatArray,
    timestamps: FloatArray | None,
    metrics: dict[str, Any],
    align: str,
    title: str,
) -> list[Path]:
    """The pictures of `vslam eval --plot OUT`: the trajectory from above and the error over
    time of `est` against `gt` ((N, 4, 4) each, associated), and report.html with `metrics`."""
    from vslam.report import figures
    from vslam.report.page import report_html

    n = len(est)
    stamps = np.arange(n, dtype=np.float64) if timestamps is None else np.asarray(timestamps)
    series = run_series(est, stamps, np.arange(n), np.zeros(0, np.int64), gt, {}, align=align)
    out.mkdir(parents=True, exist_ok=True)
    written = [
        figures.trajectory_figure(series, out / TRAJECTORY_PNG, title=title),
        figures.error_figure(series, out / ERRORS_PNG),
    ]
    pictures = [(TRAJECTORY_PNG, "Trajectory from above"), (ERRORS_PNG, "Error over time")]
    page = report_html(f"vslam eval: {title}", {"evaluation": metrics}, pictures)
    atomic_write(out / REPORT_HTML, lambda p: p.write_text(page, encoding="utf-8"))
    return [*written, out / REPORT_HTML]
