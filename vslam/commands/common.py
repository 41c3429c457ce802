"""What every `vslam` command shares: logging set-up, the error exit and the run options.

`vslam.cli` and the command modules of `vslam.commands` all use these, so every command logs in
one format and reports a bad argument the same way (`error: ...` on stderr, exit code 2), and
`vslam run` and `vslam batch` take the same run options (`vslam.runs.RunOptions`).
"""

from __future__ import annotations

import logging
from typing import Annotated

import typer

LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr at INFO when `verbose`, else at WARNING."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format=LOG_FORMAT)


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print `error: message` on stderr; returns the `typer.Exit(code)` for the caller to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


# The options `vslam run` and `vslam batch` share.
PresetOption = Annotated[
    str | None,
    typer.Option(help="kitti | kitti_accurate | euroc | synthetic | default (default: by layout)."),
]
MaxFramesOption = Annotated[
    int | None, typer.Option(min=1, help="Process at most this many frames.")
]
NoBackendOption = Annotated[
    bool, typer.Option("--no-backend", help="Visual odometry only (no iSAM2).")
]
SyncBackendOption = Annotated[
    bool,
    typer.Option(
        "--sync-backend",
        help="Map every keyframe before the next frame, in this process (deterministic; "
        "slower). By default the back end runs in its own process beside tracking.",
    ),
]
