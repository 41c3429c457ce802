"""`vslam batch SEQ_DIR... --out DIR [--ray ADDRESS]`: many sequences in parallel, on a local
process pool or a Ray cluster, and one summary table (`vslam.cluster.batch`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from vslam.commands.common import (
    MaxFramesOption,
    NoBackendOption,
    PresetOption,
    SyncBackendOption,
    fail,
    setup_logging,
)


def batch(
    sequences: Annotated[
        list[Path] | None,
        typer.Argument(help="Sequence folders (KITTI, EuRoC or vslam folder format)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output folder: OUT/NAME/ per sequence, summary.*"),
    ] = None,
    preset: PresetOption = None,
    max_frames: MaxFramesOption = None,
    no_backend: NoBackendOption = False,
    sync_backend: SyncBackendOption = False,
    workers: Annotated[
        int | None,
        typer.Option(min=1, help="Local pool size (default: min(sequences, CPUs))."),
    ] = None,
    ray: Annotated[
        str | None,
        typer.Option(
            "--ray",
            help="Run on the Ray cluster at ADDRESS (HOST:PORT of its head, or auto) instead "
            "of a local pool. VSLAM_RAY_NODE_IP names this machine's node IP if needed.",
        ),
    ] = None,
    ray_cpus: Annotated[
        float | None,
        typer.Option(
            min=0.1,
            help="CPUs each Ray task declares (default: 2 with the parallel back end, which "
            "runs in a second process; else 1).",
        ),
    ] = None,
    ray_memory_mb: Annotated[
        float, typer.Option(min=1.0, help="Memory each Ray task declares, MiB.")
    ] = 2048.0,
    progress: Annotated[bool, typer.Option(help="Show a progress bar over sequences.")] = True,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Run SLAM on every SEQ_DIR in parallel into OUT/NAME/; write OUT/summary.csv and .json.

    Exit code 1 when any sequence failed (the table says which, and why).
    """
    setup_logging(verbose)
    from vslam.cluster.batch import BatchError, Outcome, RaySettings, format_table, run_batch
    from vslam.cluster.ray_adapter import RayUnavailable
    from vslam.config import ConfigError
    from vslam.pipeline import PipelineConfig
    from vslam.runs import RunOptions

    if not sequences:
        raise fail("give at least one sequence folder (vslam batch SEQ_DIR... --out DIR)")
    if out is None:
        raise fail("--out DIR is required (the folder for the results and the summary)")
    if preset is not None:
        try:
            PipelineConfig.preset(preset)
        except ConfigError as exc:
            raise fail(str(exc)) from None
    options = RunOptions(
        preset=preset, max_frames=max_frames, backend=not no_backend, sync_backend=sync_backend
    )
    settings = None
    if ray is not None:
        settings = RaySettings(
            address=ray,
            node_ip=os.environ.get("VSLAM_RAY_NODE_IP") or None,
            num_cpus=ray_cpus,
            memory_mb=ray_memory_mb,
        )
    from tqdm import tqdm

    bar = tqdm(total=len(sequences), unit="seq", desc="batch", disable=not progress)

    failures = [0]

    def on_done(outcome: Outcome) -> None:
        failures[0] += not outcome.ok
        bar.set_postfix(failed=failures[0], refresh=False)
        bar.update(1)
        if not progress:  # a line per sequence instead of the bar, for logs and scripts
            why = f": {outcome.error}" if outcome.error else ""
            typer.echo(f"{outcome.name}: {outcome.status}{why}", err=True)

    try:
        outcomes = run_batch(
            sequences, out, options, workers=workers, ray=settings, on_done=on_done
        )
    except (BatchError, RayUnavailable) as exc:
        raise fail(str(exc)) from None
    finally:
        bar.close()
    typer.echo(format_table(outcomes))
    failed = [o for o in outcomes if not o.ok]
    typer.echo(f"wrote {out}/summary.csv and {out}/summary.json", err=True)
    if failed:
        typer.echo(
            f"error: {len(failed)} of {len(outcomes)} sequences failed: "
            + ", ".join(o.name for o in failed),
            err=True,
        )
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add the `batch` command to the `vslam` app."""
    app.command("batch")(batch)
