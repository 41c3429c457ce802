"""What every `vslam` command shares: logging set-up and the error exit.

`vslam.cli` and the command modules of `vslam.commands` all use these, so every command logs in
one format and reports a bad argument the same way (`error: ...` on stderr, exit code 2).
"""

from __future__ import annotations

import logging

import typer

LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr at INFO when `verbose`, else at WARNING."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format=LOG_FORMAT)


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print `error: message` on stderr; returns the `typer.Exit(code)` for the caller to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)
