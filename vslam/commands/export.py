"""`vslam export OUTPUT_DIR --format colmap|ply|tum|kitti --out DIR`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from vslam.commands.common import fail, setup_logging


def export(
    output_dir: Annotated[
        Path, typer.Argument(help="Output folder of `vslam run` (holding map.npz).")
    ],
    fmt: Annotated[str, typer.Option("--format", "-f", help="colmap | ply | tum | kitti")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Destination folder.")],
    colmap_format: Annotated[
        str, typer.Option(help="COLMAP model files: binary | text | both.")
    ] = "binary",
    copy_images: Annotated[
        bool,
        typer.Option(
            "--copy-images",
            help="COLMAP: also write the rectified left keyframe images to OUT/images "
            "(needs the run's sequence folder).",
        ),
    ] = False,
    max_reprojection_error: Annotated[
        float,
        typer.Option(
            min=0.0,
            help="COLMAP: drop observations reprojecting further than this (px); 0 keeps all.",
        ),
    ] = 4.0,
    min_track_length: Annotated[
        int, typer.Option(min=1, help="COLMAP: drop points seen by fewer keyframes.")
    ] = 1,
    json_out: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Export a run's map as a COLMAP model (sparse/0), PLY point cloud or TUM/KITTI trajectory."""
    from vslam.export.formats import EXPORT_FORMATS, ExportError, export_run
    from vslam.mapio import MapFormatError

    setup_logging(verbose)
    if fmt not in EXPORT_FORMATS:
        raise fail(f"--format must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    if colmap_format not in ("binary", "text", "both"):
        raise fail(f"--colmap-format must be binary, text or both, got {colmap_format!r}")
    if not output_dir.exists():
        raise fail(f"{output_dir}: no such run output folder")
    if out.exists() and not out.is_dir():
        raise fail(f"--out {out} exists and is not a folder")
    try:
        report = export_run(
            output_dir,
            fmt,  # type: ignore[arg-type]
            out,
            colmap_format=colmap_format,  # type: ignore[arg-type]
            copy_images=copy_images,
            max_reprojection_error=max_reprojection_error or None,
            min_track_length=min_track_length,
            progress=True,
        )
    except (ExportError, MapFormatError) as exc:
        raise fail(str(exc)) from None
    except OSError as exc:
        raise fail(f"cannot write to {out}: {exc}") from None
    if json_out:
        typer.echo(json.dumps(report, indent=2))
        return
    if fmt == "colmap":
        typer.echo(
            f"COLMAP model {report['folder']}: {report['images']} images, "
            f"{report['points3D']} points, {report['observations']} observations, mean "
            f"reprojection error {report['mean_reprojection_error_px']:.4f} px"
        )
    for f in report["files"]:
        if fmt != "colmap" or not f.startswith(str(out / "images")):
            typer.echo(f"wrote {f}")


def register(app: typer.Typer) -> None:
    """Add the `export` command to the `vslam` CLI."""
    app.command("export")(export)
