"""The report's pictures, drawn with matplotlib (the one module that imports it).

Figures are built on `matplotlib.figure.Figure` with the Agg canvas, never through pyplot: no
global backend is chosen, no window opens, and a server thread can draw. Each function writes
one PNG and returns its path; small sizes and 100 dpi keep a whole report under a second.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from vslam.io.atomic import atomic_write
from vslam.report.series import AXES, RunSeries, length_unit

log = logging.getLogger(__name__)

DPI = 100
#: One colour per thing drawn, the same in every figure (and in the viewer's legend).
COLORS = {
    "estimate": "#1f77b4",
    "groundtruth": "#cc3399",
    "keyframe": "#ff7f0e",
    "loop": "#2ca02c",
    "relocalised": "#9467bd",
    "lost": "#d62728",
}


def _figure(width_in: float, height_in: float, **margins: float) -> Figure:
    """A figure with fixed margins (fractions of its size; matplotlib's constrained layout
    would double the drawing time)."""
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(**{"left": 0.11, "right": 0.97, "top": 0.92, "bottom": 0.1, **margins})
    return fig


def _save(fig: Figure, path: Path) -> Path:
    atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=DPI))
    return path


def trajectory_figure(series: RunSeries, path: Path, title: str = "") -> Path:
    """The trajectory seen from above (the world axis of least extent looked along): estimate,
    ground truth, keyframes, loop closures (query to match), relocalisations, start."""
    a, b = series.top_axes()
    fig = _figure(6.4, 5.4)
    ax = fig.add_subplot()
    pos = series.positions
    if series.gt_positions is not None:
        gt = series.gt_positions
        ax.plot(
            gt[:, a],
            gt[:, b],
            color=COLORS["groundtruth"],
            lw=3.0,
            label="ground truth",
        )
    label = "estimate" + (f" ({series.align} aligned)" if series.has_groundtruth else "")
    ax.plot(pos[:, a], pos[:, b], color=COLORS["estimate"], lw=1.2, label=label)
    kf = pos[series.keyframe_rows]
    ax.scatter(kf[:, a], kf[:, b], s=9, color=COLORS["keyframe"], zorder=3, label="keyframes")
    for i, (query, match) in enumerate(series.loops):
        rows = series.rows_of([query, match])
        if len(rows) == 2:
            q, m = pos[rows]
            ax.plot(
                [q[a], m[a]],
                [q[b], m[b]],
                color=COLORS["loop"],
                lw=1.5,
                ls="--",
                label="loop closures" if i == 0 else None,
            )
    for kind, frames, marker, size in (
        ("relocalised", series.relocalised, "^", 40),
        ("lost", series.lost, "x", 18),
    ):
        rows = series.rows_of(list(frames))
        if len(rows):
            ax.scatter(
                pos[rows, a],
                pos[rows, b],
                marker=marker,
                s=size,
                color=COLORS[kind],
                zorder=4,
                label=kind,
            )
    if len(pos):
        ax.scatter(
            pos[:1, a],
            pos[:1, b],
            marker="o",
            s=50,
            facecolors="none",
            edgecolors="k",
            zorder=5,
            label="start",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{AXES[a]} (m)")
    ax.set_ylabel(f"{AXES[b]} (m)")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "trajectory from above")
    return _save(fig, path)


def _mark_events(ax, series: RunSeries, t: np.ndarray) -> None:  # noqa: ANN001
    """Loops as vertical lines, lost frames as red ticks, on an axis over time `t` (s)."""
    for query, _ in series.loops:
        rows = series.rows_of([query])
        if len(rows):
            ax.axvline(t[rows[0]], color=COLORS["loop"], lw=1.0, ls="--")
    rows = series.rows_of(list(series.lost))
    if len(rows):
        ax.plot(t[rows], np.zeros(len(rows)), "|", color=COLORS["lost"], ms=8)


def error_figure(series: RunSeries, path: Path) -> Path:
    """Translation (mm or m) and rotation (deg) error of every frame over time, after the
    alignment, with the loop closures marked."""
    assert series.trans_err_m is not None and series.rot_err_deg is not None
    t = series.timestamps - series.timestamps[0]
    factor, unit = length_unit(series.trans_err_m)
    fig = _figure(7.2, 4.6, hspace=0.12)
    top, bottom = fig.subplots(2, 1, sharex=True)
    trans = factor * series.trans_err_m
    rmse = float(np.sqrt(np.mean(series.trans_err_m**2)))
    top.plot(t, trans, color=COLORS["estimate"], lw=1.0)
    top.axhline(factor * rmse, color="k", lw=0.8, ls=":", label=f"RMSE {factor * rmse:.3f} {unit}")
    top.set_ylabel(f"translation ({unit})")
    top.set_title(f"error against ground truth ({series.align} aligned)")
    top.legend(loc="upper left", fontsize=8)
    bottom.plot(t, series.rot_err_deg, color=COLORS["keyframe"], lw=1.0)
    bottom.set_ylabel("rotation (deg)")
    bottom.set_xlabel("time (s)")
    for ax in (top, bottom):
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.set_ylim(bottom=0)
        _mark_events(ax, series, t)
    return _save(fig, path)


def stages_figure(timings_ms: Mapping[str, float], path: Path) -> Path:
    """Mean milliseconds per frame of every pipeline stage, largest first; the front end's
    `total` (its stages and their overhead) is a dotted line, not a bar."""
    total = timings_ms.get("total")
    items = sorted(
        ((k, float(v)) for k, v in timings_ms.items() if k != "total"), key=lambda kv: -kv[1]
    )
    height = 1.1 + 0.28 * max(len(items), 1)
    fig = _figure(6.4, height, left=0.16, top=1 - 0.35 / height, bottom=0.5 / height)
    ax = fig.add_subplot()
    names = [k for k, _ in items] or ["(none)"]
    values = [v for _, v in items] or [0.0]
    bars = ax.barh(names[::-1], values[::-1], color=COLORS["estimate"])
    ax.bar_label(bars, fmt="%.2f", fontsize=7, padding=2)
    if total is not None:
        ax.axvline(
            float(total),
            color="k",
            lw=0.9,
            ls=":",
            label=f"front end in all: {float(total):.2f} ms",
        )
        ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel("ms per frame (mean over the frames)")
    ax.set_title("time per frame by stage")
    ax.grid(True, axis="x", lw=0.4, alpha=0.5)
    return _save(fig, path)


def timeline_figure(series: RunSeries, frame_ms: Sequence[float] | None, path: Path) -> Path:
    """Per-frame processing time (when known) over the frames, and below it the keyframes,
    loop closures (an arc from the matched frame to the query), relocalisations and lost
    frames on the same frame axis."""
    has_time = frame_ms is not None and len(frame_ms) > 0
    fig = (
        _figure(7.2, 4.2, bottom=0.2, hspace=0.1)
        if has_time
        else _figure(7.2, 2.2, bottom=0.38, top=0.95, left=0.04)
    )
    if has_time:
        top, strip = fig.subplots(2, 1, sharex=True, height_ratios=(2.2, 1))
        ms = np.asarray(frame_ms, dtype=np.float64)
        # Processing order: the frames before the map started come first.
        first = int(series.frames[0]) if len(series.frames) else 0
        x = np.arange(len(ms)) + max(first - (len(ms) - len(series.frames)), 0)
        top.plot(x, ms, color=COLORS["estimate"], lw=0.8, label="frame")
        kf_frames = series.frames[series.keyframe_rows]
        at = np.searchsorted(x, kf_frames).clip(0, len(ms) - 1)
        top.scatter(x[at], ms[at], s=10, color=COLORS["keyframe"], zorder=3, label="keyframe")
        top.set_ylabel("ms per frame")
        top.set_title("processing time per frame")
        top.grid(True, lw=0.4, alpha=0.5)
        top.legend(loc="upper right", fontsize=8)
    else:
        strip = fig.add_subplot()
    kf_frames = series.frames[series.keyframe_rows]
    strip.vlines(kf_frames, 0.0, 0.4, color=COLORS["keyframe"], lw=0.8)
    for query, match in series.loops:
        mid, half = (query + match) / 2.0, abs(query - match) / 2.0
        theta = np.linspace(0.0, np.pi, 40)
        strip.plot(mid + half * np.cos(theta), 0.5 + 0.45 * np.sin(theta), color=COLORS["loop"])
    if series.relocalised:
        strip.scatter(
            series.relocalised,
            np.full(len(series.relocalised), 0.2),
            marker="^",
            s=40,
            color=COLORS["relocalised"],
            zorder=3,
        )
    if series.lost:
        strip.scatter(
            series.lost,
            np.full(len(series.lost), 0.2),
            marker="x",
            s=16,
            color=COLORS["lost"],
            zorder=3,
        )
    handles = [
        Line2D([], [], color=COLORS["keyframe"], lw=1, label=f"keyframes ({len(kf_frames)})"),
        Line2D([], [], color=COLORS["loop"], label=f"loops ({len(series.loops)})"),
        Line2D(
            [],
            [],
            color=COLORS["relocalised"],
            marker="^",
            ls="",
            label=f"relocalised ({len(series.relocalised)})",
        ),
        Line2D([], [], color=COLORS["lost"], marker="x", ls="", label=f"lost ({len(series.lost)})"),
    ]
    strip.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.5),
        ncol=4,
        fontsize=8,
        frameon=False,
    )
    strip.set_yticks([])
    strip.set_ylim(0.0, 1.0)
    strip.set_xlabel("frame")
    if len(series.frames):
        strip.set_xlim(min(0, int(series.frames[0])) - 0.5, int(series.frames[-1]) + 0.5)
    return _save(fig, path)
