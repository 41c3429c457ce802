"""`vslam variant SRC OUT`: write a there-and-back, blackout or disparity-offset variant to disk."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Annotated

import typer

from vslam.commands.common import fail, setup_logging


def _parse_blackout(text: str) -> tuple[int, int]:
    """(start, count) from "START" or "START:COUNT" (count 5 when omitted)."""
    head, _, tail = text.partition(":")
    try:
        start, count = int(head), int(tail) if tail else 5
    except ValueError:
        raise fail(f"--blackout must be START or START:COUNT (integers), got {text!r}") from None
    return start, count


def variant(
    source: Annotated[Path, typer.Argument(help="Source sequence (KITTI, EuRoC or folder).")],
    out: Annotated[Path, typer.Argument(help="Output folder (vslam folder format).")],
    there_and_back: Annotated[
        bool,
        typer.Option(
            "--there-and-back", help="Forward, then back to frame 0 over every STEP-th frame."
        ),
    ] = False,
    blackout: Annotated[
        str | None,
        typer.Option(help="Black out frames START..START+COUNT-1 (START or START:COUNT, 5)."),
    ] = None,
    disparity_offset: Annotated[
        float | None,
        typer.Option(
            help="Add PX to every disparity (shift the right images by -PX): a rectification error."
        ),
    ] = None,
    step: Annotated[int, typer.Option(min=1, help="Frames per step on the way back.")] = 2,
    gain: Annotated[float, typer.Option(min=0.01, help="Exposure gain on the way back.")] = 0.8,
    noise: Annotated[float, typer.Option(min=0.0, help="Noise sigma on the way back.")] = 2.0,
    seed: Annotated[int, typer.Option(help="Seeds the noise.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing folder.")] = False,
) -> None:
    """Write a test variant of SOURCE to OUT: there and back, a blackout or a disparity offset."""
    setup_logging(False)
    from vslam.io import SequenceError, open_sequence
    from vslam.synthetic import variants

    if int(there_and_back) + (blackout is not None) + (disparity_offset is not None) != 1:
        raise fail(
            "give exactly one of --there-and-back, --blackout START[:COUNT] "
            "and --disparity-offset PX"
        )
    if out.exists() and not out.is_dir():
        raise fail(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise fail(f"{out} exists and is not empty; pass --overwrite to replace it")
    try:
        seq = open_sequence(source)
    except (SequenceError, FileNotFoundError, NotADirectoryError) as exc:
        raise fail(str(exc)) from None
    try:
        if there_and_back:
            made = variants.there_and_back(seq, step=step, gain=gain, noise_sigma=noise, seed=seed)
        elif disparity_offset is not None:
            made = variants.disparity_offset(seq, disparity_offset)
        else:
            assert blackout is not None
            start, count = _parse_blackout(blackout)
            made = variants.blackout(seq, start, count)
    except ValueError as exc:
        raise fail(str(exc)) from None
    if out.exists():
        shutil.rmtree(out)
    try:
        variants.write_variant(made, out)
    except (SequenceError, OSError) as exc:
        shutil.rmtree(out, ignore_errors=True)  # no half-written sequence is left behind
        what = f"reading {source}" if isinstance(exc, SequenceError) else f"writing {out}"
        raise fail(f"{exc} ({what}; nothing written)") from None
    typer.echo(f"wrote {made.name}: {len(made)} stereo frames to {out}/")


def register(app: typer.Typer) -> None:
    """Add the `variant` command to the `vslam` app."""
    app.command("variant")(variant)
