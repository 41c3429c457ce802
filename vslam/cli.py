"""The `vslam` command line: run, eval, synth, demo."""

from __future__ import annotations

import json
import logging
import sys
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
from vslam.config import ConfigError

app = typer.Typer(
    name="vslam",
    help="Stereo visual SLAM: run sequences, evaluate trajectories, render synthetic data.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

log = logging.getLogger("vslam")


def _print_version(value: bool) -> None:
    if not value:
        return
    from importlib.metadata import PackageNotFoundError, version

    try:
        number = version("vslam")
    except PackageNotFoundError:  # run from a checkout that is not installed
        from vslam import __version__ as number
    typer.echo(f"vslam {number}")
    raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_print_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """Stereo visual SLAM: run sequences, evaluate trajectories, render synthetic data."""


def _format_metrics(summary: dict) -> str:
    ev = summary.get("evaluation")
    lines = [
        f"frames {summary['frames']}  keyframes {summary['keyframes']}  "
        f"landmarks {summary['landmarks']}  lost {len(summary['lost_frames'])}  "
        f"fps {summary['fps']:.1f} (run: until the map is final)"
    ]
    lag = (summary.get("realtime") or {}).get("backend_lag_keyframes")
    if summary.get("tracking_fps"):
        line = f"tracking {summary['tracking_fps']:.1f} fps (until the last frame's pose)"
        if lag:
            line += f";  back-end lag {lag['mean']:.1f} keyframes mean, {lag['max']:.0f} max"
        lines.append(line)
    if ev:
        from vslam.report.page import length_text as mm

        rpe, end = ev["rpe_frames"], ev["endpoint"]
        lines.append(
            f"ATE RMSE {mm(ev['ate']['rmse_m'])} (SE(3) aligned) over "
            f"{ev['path_length_m']:.3f} m;  RPE {mm(rpe['trans_rmse_m'])}/frame, "
            f"{rpe['rot_rmse_deg']:.4f} deg/frame;  end-point drift "
            f"{mm(end['error_m'])} ({end['error_pct']:.3f} %)"
        )
        k = ev.get("kitti") or {}
        if k.get("num_segments"):
            lines.append(
                f"KITTI drift {k['trans_pct']:.2f} % , {k['rot_deg_per_m']:.4f} deg/m "
                f"({k['num_segments']} segments)"
            )
    loops, reloc = summary.get("loops") or [], summary.get("relocalization") or {}
    if loops or reloc.get("attempts"):
        pairs = ", ".join(f"{lp['query_frame']}->{lp['match_frame']}" for lp in loops[:5])
        lines.append(
            f"loops {len(loops)}{f' ({pairs})' if pairs else ''};  relocalised "
            f"{len(reloc.get('successes', []))} of {reloc.get('attempts', 0)} attempts, "
            f"{len(reloc.get('stayed_lost', []))} frames stayed lost"
        )
    return "\n".join(lines)


@app.command()
def run(
    sequence: Annotated[
        Path,
        typer.Argument(
            help="Sequence folder (KITTI, EuRoC or vslam folder format), or a ROS 1 .bag file "
            "or ROS 2 bag folder (with --left and --right)."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")],
    preset: PresetOption = None,
    max_frames: MaxFramesOption = None,
    no_backend: NoBackendOption = False,
    sync_backend: SyncBackendOption = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
    view: Annotated[
        bool,
        typer.Option(
            "--view",
            help="Watch the run live in a browser viewer on 127.0.0.1 (prints the URL; "
            "after the run it stays up until Ctrl+C).",
        ),
    ] = False,
    view_port: Annotated[
        int,
        typer.Option(
            "--view-port", min=0, max=65535, help="Viewer port (0: any free; busy: the next free)."
        ),
    ] = 8080,
    start_map: Annotated[
        Path | None,
        typer.Option(
            "--map",
            help="Start from the map of an earlier run (its output folder or its map.npz): "
            "poses are reported in that map's frame and the map grows.",
        ),
    ] = None,
    localize_only: Annotated[
        bool,
        typer.Option(
            "--localize-only", help="With --map: track in the saved map without adding keyframes."
        ),
    ] = False,
    left: Annotated[
        str | None, typer.Option("--left", help="ROS bag: the left rectified image topic.")
    ] = None,
    right: Annotated[
        str | None, typer.Option("--right", help="ROS bag: the right rectified image topic.")
    ] = None,
    calib: Annotated[
        Path | None,
        typer.Option(
            "--calib",
            help="Camera file replacing the sequence's (a bag's camera_info): KITTI calib.txt, "
            "vslam calib.yaml, ORB-SLAM3 or stella_vslam settings.",
        ),
    ] = None,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="YAML file: preset, camera and pipeline parameter overrides (or an ORB-SLAM3 / "
            "stella_vslam settings file, for its camera).",
        ),
    ] = None,
    no_report: Annotated[
        bool, typer.Option("--no-report", help="Do not write report.html and its PNGs.")
    ] = False,
) -> None:
    """Run stereo SLAM on SEQUENCE and write trajectories, map.ply and summary.json to OUT."""
    setup_logging(verbose)
    from vslam.io import SequenceError
    from vslam.mapio import MapFormatError
    from vslam.runs import OutputWriteError, RunOptions, clear_outputs, execute_run, open_run

    if localize_only and start_map is None:
        raise fail("--localize-only needs --map (the saved map to localise in)")
    options = RunOptions(
        preset=preset,
        max_frames=max_frames,
        backend=not no_backend,
        sync_backend=sync_backend,
        start_map=start_map,
        localize_only=localize_only,
        left_topic=left,
        right_topic=right,
        calib=calib,
        config_file=config_file,
        report=not no_report,
    )
    try:  # before anything is written: bad input leaves OUT as it was
        opened = open_run(sequence, options)
    except (
        SequenceError,
        FileNotFoundError,
        NotADirectoryError,
        MapFormatError,
        ConfigError,
    ) as exc:
        raise fail(str(exc)) from None
    if out.exists() and not out.is_dir():
        raise fail(f"--out {out} exists and is not a folder")
    clear_outputs(out)
    typer.echo(opened.describe(), err=True)
    loaded = opened.start
    if loaded is not None:
        typer.echo(
            f"starting from map {loaded.path}: {len(loaded.slam_map)} keyframes, "
            f"{len(loaded.slam_map.landmarks)} landmarks"
            + (" (localize only)" if localize_only else ""),
            err=True,
        )
    viewer = None
    seq = opened.sequence
    frames, subscribers = None, ()
    if view:
        from vslam.viewer import SlamViewer, ViewerConfig, tap_images

        viewer = SlamViewer(ViewerConfig(port=view_port), camera=seq.camera)
        viewer.set_ground_truth(seq.groundtruth)
        frames, subscribers = tap_images(seq, viewer), (viewer.on_event,)
        typer.echo(f"viewer: {viewer.url}", err=True)
    try:
        try:
            result, summary = execute_run(
                opened, out, frames=frames, subscribers=subscribers, progress=progress
            )
        except SequenceError as exc:
            raise fail(f"{exc} (no results written)") from None
        except OutputWriteError as exc:
            raise fail(str(exc)) from None
        typer.echo(_format_metrics(summary))
        typer.echo(f"wrote {out}/")
        if viewer is not None:
            from vslam.viewer.uncertainty import show_uncertainty

            viewer.show_result(result)  # the final optimised poses move the existing nodes
            viewer.sync()
            show_uncertainty(
                viewer,
                result.frame_indices,
                result.world_from_cam,
                result.keyframe_indices,
                result.keyframe_covariances,
            )
            try:
                typer.echo(f"viewer: {viewer.url}  (run finished; Ctrl+C to stop)", err=True)
                viewer.wait()
            except KeyboardInterrupt:  # the results are written: Ctrl+C just ends the viewer
                pass
    finally:
        if viewer is not None:
            viewer.close()


@app.command("eval")
def eval_(
    estimate: Annotated[
        Path, typer.Argument(help="Estimated trajectory (TUM, KITTI or EuRoC CSV).")
    ],
    ground_truth: Annotated[Path, typer.Argument(help="Ground truth trajectory, same formats.")],
    align: Annotated[str, typer.Option(help="se3 | sim3 | none")] = "se3",
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the full metrics as JSON.")
    ] = False,
    plot: Annotated[
        Path | None,
        typer.Option(
            "--plot",
            help="Write report_trajectory.png (from above), report_errors.png (translation and "
            "rotation error over time) and report.html into this folder.",
        ),
    ] = None,
    gt_frame: Annotated[
        str,
        typer.Option(
            "--gt-frame",
            help="camera: GROUND_TRUTH is of the estimate's camera; body: of a body (EuRoC's "
            "IMU) with the camera at --t-bs.",
        ),
    ] = "camera",
    t_bs: Annotated[
        Path | None,
        typer.Option(
            "--t-bs",
            help="With --gt-frame body: body_from_camera as 16 (or 12) numbers, a EuRoC "
            "cam0 sensor.yaml (rectified as vslam does when cam1's is beside it) or a EuRoC "
            "dataset folder.",
        ),
    ] = None,
) -> None:
    """Print ATE, RPE and drift of ESTIMATE against GROUND_TRUTH (lengths to the micrometre)."""
    from vslam.eval import evaluate
    from vslam.io import SequenceError
    from vslam.report.page import length_text as mm

    if align not in ("se3", "sim3", "none"):
        raise fail(f"--align must be se3, sim3 or none, got {align!r}")
    if gt_frame not in ("camera", "body"):
        raise fail(f"--gt-frame must be camera or body, got {gt_frame!r}")
    if (gt_frame == "body") != (t_bs is not None):
        raise fail("--gt-frame body needs --t-bs FILE, and --t-bs needs --gt-frame body")
    if plot is not None and plot.exists() and not plot.is_dir():
        raise fail(f"--plot {plot} exists and is not a folder")
    try:
        est, est_t = _read_trajectory(estimate)
        gt, gt_t = _read_trajectory(ground_truth)
        if t_bs is not None:
            from vslam.io.extrinsics import camera_groundtruth, read_body_from_camera

            gt = camera_groundtruth(gt, read_body_from_camera(t_bs))
    except (SequenceError, OSError, ValueError) as exc:
        raise fail(str(exc)) from None
    est, gt, stamps = _associate(est, est_t, gt, gt_t)
    try:
        metrics = evaluate(est, gt, mode=align)  # type: ignore[arg-type]
    except ValueError as exc:
        raise fail(str(exc)) from None
    if plot is not None:
        from vslam.report import write_eval_plots

        try:
            write_eval_plots(plot, est, gt, stamps, metrics, align, estimate.name)
        except OSError as exc:
            raise fail(f"cannot write the plots to {plot}: {exc}") from None
    if json_out:
        typer.echo(json.dumps(metrics, indent=2))
        return
    ate, rpe, end = metrics["ate"], metrics["rpe_frames"], metrics["endpoint"]
    typer.echo(
        f"poses {metrics['num_poses']}  path {metrics['path_length_m']:.3f} m\n"
        f"ATE RMSE {mm(ate['rmse_m'])}  (mean {mm(ate['mean_m'])}, max {mm(ate['max_m'])}, "
        f"align {align}, scale {ate['scale']:.6f})\n"
        f"RPE {mm(rpe['trans_rmse_m'])}/frame  {rpe['rot_rmse_deg']:.4f} deg/frame\n"
        f"end-point drift {mm(end['error_m'])} ({end['error_pct']:.3f} %)"
    )
    k = metrics.get("kitti") or {}
    if k.get("num_segments"):
        typer.echo(f"KITTI drift {k['trans_pct']:.3f} %  {k['rot_deg_per_m']:.5f} deg/m")
    if plot is not None:
        typer.echo(f"wrote {plot}/report.html")


def _read_trajectory(path: Path):  # noqa: ANN202
    """(poses (N,4,4), timestamps (N,) or None) from a TUM, KITTI or EuRoC CSV file."""
    from vslam.io import read_euroc, read_kitti, read_tum

    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        with path.open() as f:
            first = next((ln for ln in f if ln.strip() and not ln.startswith("#")), "")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text trajectory file") from None
    if "," in first:
        traj = read_euroc(path)
        return traj.poses, traj.timestamps
    n = len(first.split())
    if n == 12:
        return read_kitti(path), None
    if n == 8:
        traj = read_tum(path)
        return traj.poses, traj.timestamps
    raise ValueError(f"{path}: not a TUM (8 columns), KITTI (12) or EuRoC CSV trajectory")


def _associate(est, est_t, gt, gt_t):  # noqa: ANN001, ANN202
    """(est, gt, timestamps or None): poses matched by timestamp (nearest within 10 ms) when
    both have them, else by order."""
    from vslam.io import nearest_timestamps

    if est_t is None or gt_t is None:
        n = min(len(est), len(gt))
        return est[:n], gt[:n], None if est_t is None else est_t[:n]
    rows, gap = nearest_timestamps(gt_t, est_t)
    ok = gap <= 0.01
    return est[ok], gt[rows[ok]], est_t[ok]


def _frame_range(text: str | None) -> tuple[int | None, int]:
    """`--frames` as (number of frames or None, first frame): "N" or "A:B" (frames A .. B-1)."""
    if text is None:
        return None, 0
    try:
        if ":" in text:
            a, b = (int(x) for x in text.split(":"))
            count, first = b - a, a
        else:
            count, first = int(text), 0
    except ValueError:
        raise fail(f"--frames must be N or A:B (frames A to B-1), got {text!r}") from None
    if first < 0 or count < 2:
        raise fail(f"--frames must name at least 2 frames from frame 0 on, got {text!r}")
    return count, first


@app.command()
def synth(
    out: Annotated[Path, typer.Argument(help="Output folder (vslam folder format).")],
    frames: Annotated[
        str | None,
        typer.Option(
            help="Number of stereo frames N (40; loop: 440; a preset: its own), or A:B for "
            "frames A to B-1 of the poses (street only)."
        ),
    ] = None,
    width: Annotated[int | None, typer.Option(min=32, help="(320; a street: its own)")] = None,
    height: Annotated[int | None, typer.Option(min=32, help="(240; a street: its own)")] = None,
    turns: Annotated[
        float | None,
        typer.Option(help="Fraction of the circle travelled (0.25), or laps of the loop (1.1)."),
    ] = None,
    trajectory: Annotated[
        str | None,
        typer.Option(help="circle | line | loop (around a central block, 400 frames a lap)"),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            help="Start from a render preset: default | loop | movers | mover_crossing | kitti00 "
            "(a street along KITTI 00's ground truth, KITTI camera; its frames and turns unless "
            "given)."
        ),
    ] = None,
    poses: Annotated[
        Path | None,
        typer.Option(
            help="KITTI pose file: render a street along these poses (KITTI camera). "
            "--preset kitti00 needs KITTI 00's (KITTI_00_gt.txt), here or in VSLAM_KITTI00_POSES."
        ),
    ] = None,
    movers: Annotated[
        int | None, typer.Option(min=0, help="Independently moving textured boxes.")
    ] = None,
    mover_speed: Annotated[float | None, typer.Option(help="Speed of the movers, m/s.")] = None,
    noise: Annotated[float, typer.Option(help="Image noise sigma, grey levels.")] = 1.0,
    seed: Annotated[int, typer.Option()] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing sequence.")] = False,
) -> None:
    """Render a synthetic stereo sequence (textured room or street, exact ground truth)."""
    setup_logging(False)
    import shutil

    import numpy as np

    from vslam.synthetic.movers import mover_tracks, read_coverage
    from vslam.synthetic.render import RenderConfig, write_sequence
    from vslam.synthetic.render import trajectory as path_of
    from vslam.synthetic.rig import kitti00_config

    if trajectory not in (None, "circle", "line", "loop"):
        raise fail(f"--trajectory must be circle, line or loop, got {trajectory!r}")
    count, first = _frame_range(frames)
    try:
        street = preset is not None and preset.lower() == "kitti00"
        if poses is not None and preset is not None and not street:
            raise fail(f"--poses needs a street preset, not {preset!r}")
        if street or poses is not None:
            # --poses, else VSLAM_KITTI00_POSES (kitti00_config says what to pass if neither)
            base = kitti00_config(poses)
        elif preset is not None:
            base = RenderConfig.preset(preset)
        elif trajectory == "loop":
            base = RenderConfig.preset("loop")
        else:
            base = RenderConfig(turns=0.25, num_frames=40)
        if first and base.scene != "street":
            raise fail("--frames A:B needs poses to pick frames from (--preset kitti00)")
        changes: dict[str, object] = {"noise_sigma": noise, "seed": seed}
        for name, value in (
            ("num_frames", count),
            ("first_frame", first if first else None),
            ("turns", turns),
            ("trajectory", trajectory),
            ("movers", movers),
            ("mover_speed", mover_speed),
        ):
            if value is not None:
                changes[name] = value
        config = base.with_(**changes)
        if base.scene != "street":
            config = config.resized(width or 320, height or 240)
        elif width is not None or height is not None:
            config = config.resized(width or config.width, height or config.height)
        try:
            path_of(config)  # reads and checks the poses file before anything is written
        except (OSError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise fail(f"cannot read the poses: {exc}") from None
        mover_tracks(config)  # movers that cannot be placed are refused before any writing
    except ConfigError as exc:
        raise fail(str(exc)) from None
    if out.exists() and not out.is_dir():
        raise fail(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise fail(f"{out} exists and is not empty; pass --overwrite to replace it")
        shutil.rmtree(out)
    write_sequence(config, out, progress=True)
    typer.echo(
        f"wrote {config.num_frames} stereo frames ({config.width}x{config.height}) to {out}/"
    )
    if config.movers:
        share = read_coverage(out)
        typer.echo(
            f"{config.movers} movers (movers.json, labels/) cover {100 * np.median(share):.1f} % "
            f"of the left image (median), {100 * share.max():.1f} % at most, "
            f"at least 40 % in {int(np.sum(share >= 0.4))} frames"
        )


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("out/demo"),
    sequence: Annotated[
        Path | None,
        typer.Option(
            help="Sequence to run (default: the sample, rendered on first use into "
            "$VSLAM_CACHE_DIR or ~/.cache/vslam)."
        ),
    ] = None,
) -> None:
    """Run the full pipeline on the synthetic sample (or SEQUENCE) and print its accuracy."""
    if sequence is None:
        from vslam.sample import sample_sequence

        try:
            sequence = sample_sequence()
        except OSError as exc:
            raise fail(str(exc)) from None
    run(
        sequence=sequence,
        out=out,
        preset=None,
        max_frames=None,
        no_backend=False,
        progress=True,
        verbose=False,
    )


# Commands that live in their own modules (service, viewer, exports, SfM, batch): each defines
# `register(app: typer.Typer) -> None`. A module that is not installed is skipped.
COMMAND_MODULES = (
    "vslam.commands.serve",
    "vslam.commands.keys",
    "vslam.commands.view",
    "vslam.commands.export",
    "vslam.commands.sfm",
    "vslam.commands.variant",
    "vslam.commands.batch",
)


def _register_commands() -> None:
    import importlib

    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(app)


_register_commands()


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
