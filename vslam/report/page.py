"""report.html: the summary figures of a run as a table, and its pictures (self-contained HTML
that links the PNGs next to it; no script, no network)."""

from __future__ import annotations

import html
from collections.abc import Sequence
from typing import Any

STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em auto; max-width: 980px; color: #222 }
h1 { font-size: 1.4em } table { border-collapse: collapse; margin: 0.5em 0 1.5em }
td, th { padding: 2px 12px 2px 0; text-align: left; vertical-align: top }
th { font-weight: 600; color: #555 } figure { margin: 0 0 1.5em }
img { max-width: 100%; border: 1px solid #ddd } figcaption { color: #555 }
"""


def length_text(value_m: float | None) -> str:
    """A length to the micrometre: "2.275 mm" below 1 m, else "1.234567 m"; "n/a" for None."""
    if value_m is None:
        return "n/a"
    return f"{1e3 * value_m:.3f} mm" if abs(value_m) < 1.0 else f"{value_m:.6f} m"


_mm = length_text


def summary_rows(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, value) rows of the summary figures: counts, rates, accuracy, loops."""
    rows: list[tuple[str, str]] = []
    for key, label in (("sequence", "sequence"), ("layout", "layout"), ("preset", "preset")):
        if summary.get(key) is not None:
            rows.append((label, str(summary[key])))
    if "frames" in summary:
        rows += [
            ("frames", str(summary["frames"])),
            ("keyframes", str(summary.get("keyframes", ""))),
            ("landmarks", str(summary.get("landmarks", ""))),
            ("lost frames", str(len(summary.get("lost_frames") or []))),
        ]
    if summary.get("run_fps") is not None:
        rows.append(("run rate", f"{summary['run_fps']:.2f} fps (until the map is final)"))
    if summary.get("tracking_fps"):
        rows.append(("tracking rate", f"{summary['tracking_fps']:.2f} fps"))
    ev = summary.get("evaluation")
    if ev:
        ate = ev["ate"]
        rows.append(
            (
                "ATE",
                f"RMSE {_mm(ate['rmse_m'])}, mean {_mm(ate['mean_m'])}, max {_mm(ate['max_m'])} "
                f"({ev.get('align_mode', 'se3')} aligned, {ev['num_poses']} poses)",
            )
        )
        rpe = ev["rpe_frames"]
        if rpe.get("trans_rmse_m") is not None:
            rows.append(
                ("RPE", f"{_mm(rpe['trans_rmse_m'])}, {rpe['rot_rmse_deg']:.4f} deg per frame")
            )
        rows.append(("path length", f"{ev['path_length_m']:.3f} m (ground truth)"))
        end = ev.get("endpoint") or {}
        if end.get("error_m") is not None:
            rows.append(
                ("end-point drift", f"{_mm(end['error_m'])} ({end['error_pct']:.3f} % of path)")
            )
        k = ev.get("kitti") or {}
        if k.get("num_segments"):
            rows.append(("KITTI drift", f"{k['trans_pct']:.3f} %, {k['rot_deg_per_m']:.5f} deg/m"))
    elif "frames" in summary:
        rows.append(("ground truth", "none: no accuracy figures"))
    loops = summary.get("loops")
    if loops is not None:
        pairs = ", ".join(f"{lp['query_frame']}&rarr;{lp['match_frame']}" for lp in loops[:8])
        rows.append(("loop closures", f"{len(loops)}" + (f" ({pairs})" if pairs else "")))
    reloc = summary.get("relocalization")
    if reloc:
        rows.append(
            (
                "relocalisation",
                f"{len(reloc.get('successes') or [])} of {reloc.get('attempts', 0)} attempts; "
                f"{len(reloc.get('stayed_lost') or [])} frames stayed lost",
            )
        )
    return rows


def report_html(title: str, summary: dict[str, Any], pictures: Sequence[tuple[str, str]]) -> str:
    """The page: `title`, the summary table and the `pictures` ((file name, caption) pairs)."""
    esc = html.escape
    cells = "\n".join(
        # values may hold &rarr; built above; everything from outside is escaped here
        f"<tr><th>{esc(k)}</th><td>{esc(v).replace('&amp;rarr;', '&rarr;')}</td></tr>"
        for k, v in summary_rows(summary)
    )
    figures = "\n".join(
        f'<figure><img src="{esc(name)}" alt="{esc(caption)}">'
        f"<figcaption>{esc(caption)}</figcaption></figure>"
        for name, caption in pictures
    )
    return (
        '<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{esc(title)}</title><style>{STYLE}</style></head><body>\n"
        f"<h1>{esc(title)}</h1>\n<table>\n{cells}\n</table>\n{figures}\n</body></html>\n"
    )
