"""`vslam view OUTPUT_DIR`: replay a finished run in the browser viewer."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vslam.commands.common import fail, setup_logging
from vslam.config import ConfigError


def view(
    output_dir: Annotated[
        Path, typer.Argument(help="Output folder of `vslam run` (trajectory_tum.txt, map.ply...).")
    ],
    port: Annotated[
        int, typer.Option(min=0, max=65535, help="Port (0: any free; busy: the next free one).")
    ] = 8080,
    host: Annotated[
        str, typer.Option(help="Interface to bind; 0.0.0.0 exposes the viewer to the network.")
    ] = "127.0.0.1",
    max_points: Annotated[
        int, typer.Option(min=1, help="Most points sent to the browser (voxel downsampled).")
    ] = 200_000,
    color_by: Annotated[str, typer.Option(help="Initial point colours: height | intensity.")] = (
        "height"
    ),
    sequence: Annotated[
        Path | None,
        typer.Option(help="The run's sequence, for ground truth (default: from summary.json)."),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Serve a finished run (keyframes, trajectory, map, ground truth) in a browser viewer."""
    setup_logging(verbose)
    from vslam.viewer import ViewerConfig, replay_viewer

    try:
        config = ViewerConfig(max_points=max_points, color_by=color_by)  # type: ignore[arg-type]
    except ConfigError as exc:
        raise fail(str(exc)) from None
    try:
        viewer = replay_viewer(output_dir, host=host, port=port, config=config, sequence=sequence)
    except (FileNotFoundError, ValueError) as exc:
        raise fail(str(exc)) from None
    try:
        s = viewer.status()
        typer.echo(
            f"{output_dir}: {s.frames} frames, {s.keyframes} keyframes, {s.landmarks} points",
            err=True,
        )
        typer.echo(f"viewer: {viewer.url}  (Ctrl+C to stop)", err=True)
        viewer.wait()
    except KeyboardInterrupt:  # Ctrl+C is how the viewer is meant to end
        pass
    finally:
        viewer.close()


def register(app: typer.Typer) -> None:
    """Add the `view` command to the `vslam` app."""
    app.command("view")(view)
