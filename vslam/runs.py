"""Running one sequence into an output folder: what `vslam run` and `vslam batch` share.

`open_run` opens the sequence and builds the pipeline config (every check that needs no
processing), `execute_run` runs SLAM and writes every output file (`vslam.outputs`), and
`run_sequence` does both for a batch, where nobody watches the run.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vslam.config import layout_preset

if TYPE_CHECKING:
    from vslam.frames import StereoFrame
    from vslam.io import StereoSequence
    from vslam.map.reuse import LoadedMap
    from vslam.pipeline import PipelineConfig, PipelineResult


class OutputWriteError(Exception):
    """The results of a finished run could not be written (disk full, no permission, ...)."""


@dataclass(frozen=True)
class RunOptions:
    """How to run a sequence: the options of `vslam run` and `vslam batch`.

    preset: config preset name; None picks the layout's (`vslam.config.layout_preset`).
    max_frames: process at most this many frames (None: all).
    backend: run the iSAM2 back end (False: visual odometry only).
    sync_backend: map every keyframe before the next frame, in this process (deterministic);
        False runs the back end in its own process beside tracking.
    start_map: start from the map of an earlier run (its folder or map.npz).
    localize_only: with `start_map`, track in it without adding keyframes.
    left_topic, right_topic: image topics when the sequence is a ROS bag (`vslam.io.rosbag`).
    calib: camera file replacing the sequence's calibration (`vslam.io.settings`: KITTI
        calib.txt, vslam calib.yaml, ORB-SLAM3 / stella_vslam settings).
    config_file: `--config` file: preset, camera and parameter overrides (`vslam.overrides`).
    report: write report.html and its PNGs (about 0.4 s, 0.8 s with matplotlib's import).
    """

    preset: str | None = None
    max_frames: int | None = None
    backend: bool = True
    sync_backend: bool = False
    start_map: Path | None = None
    localize_only: bool = False
    left_topic: str | None = None
    right_topic: str | None = None
    calib: Path | None = None
    config_file: Path | None = None
    report: bool = True


@dataclass(frozen=True)
class OpenedRun:
    """A sequence opened and checked, with the config to run it with."""

    path: Path
    sequence: StereoSequence
    layout: str
    preset: str
    config: PipelineConfig
    options: RunOptions
    start: LoadedMap | None = None

    def describe(self) -> str:
        """One line: folder, layout, frames and preset."""
        frames = len(self.sequence)
        return f"{self.path}: {self.layout} layout, {frames} frames, preset {self.preset}"


def open_run(sequence: Path, options: RunOptions) -> OpenedRun:
    """Open `sequence` (layout detected), load the start map and build the config.

    Nothing is written. Raises (each message names the offending file or setting):
        SequenceError: not a sequence folder, or a bad calibration, count or first image.
        FileNotFoundError, NotADirectoryError: the folder vanished while being opened.
        MapFormatError: `options.start_map` is not a usable map for this camera.
        ConfigError: unknown preset.
    """
    from vslam.io import detect_layout, open_sequence
    from vslam.map.reuse import load_slam_map
    from vslam.pipeline import PipelineConfig
    from vslam.runs_inputs import open_input

    conf = None
    if options.config_file is not None:
        from vslam.overrides import read_config_file

        conf = read_config_file(options.config_file)
    opened = open_input(sequence, options, conf)
    if opened is not None:
        layout, seq = opened
    else:
        layout = detect_layout(sequence)
        seq = open_sequence(sequence, max_frames=options.max_frames)
    start = None if options.start_map is None else load_slam_map(options.start_map, seq.camera)
    name = options.preset or (conf.preset if conf else None) or layout_preset(layout)
    config = PipelineConfig.preset(name)
    if conf is not None and conf.pipeline:
        from vslam.overrides import apply_overrides

        config = apply_overrides(config, conf.pipeline)
    config = config.with_(parallel=not options.sync_backend)
    if not options.backend:
        config = config.with_(use_backend=False)
    if options.localize_only:
        config = config.with_(localize_only=True)
    return OpenedRun(Path(sequence), seq, layout, name, config, options, start)


def clear_outputs(out: Path) -> None:
    """Remove the result files of an earlier run from `out`, so that a failed run never leaves
    an old summary.json claiming to be complete."""
    from vslam.outputs import OUTPUT_FILES, REPORT_OUTPUT_FILES

    for stale in (*OUTPUT_FILES, *REPORT_OUTPUT_FILES):
        (out / stale).unlink(missing_ok=True)


def execute_run(
    run: OpenedRun,
    out: Path,
    *,
    label: str | None = None,
    frames: Iterable[StereoFrame] | None = None,
    subscribers: Sequence[Callable[[Any], None]] = (),
    progress: bool = False,
) -> tuple[PipelineResult, dict[str, Any]]:
    """Run SLAM over `run` and write every output file into `out`; (result, summary).

    Args:
        label: the sequence path recorded in summary.json and map.npz (default: the resolved
            folder); a batch task that runs a copy of the folder names the original here.
        frames: the frames to process (default: the sequence; a viewer taps them).
        subscribers: event callbacks besides the run's own recorder (a live viewer).
        progress: show a tqdm bar over frames.
    Raises:
        SequenceError: an image is unreadable mid-run, or no frame could start a map; nothing
            has been written then.
        OutputWriteError: the results could not be written to `out` (every output file it
            had written already is removed: each is written to a temporary name and renamed).
    """
    from vslam.mapio import keyframe_frame_ids
    from vslam.outputs import image_name, write_outputs
    from vslam.pipeline import Pipeline
    from vslam.pipeline.records import RunRecorder

    seq, options = run.sequence, run.options
    recorder = RunRecorder()
    pipeline = (
        Pipeline(seq.camera, run.config)
        if run.start is None
        else Pipeline(seq.camera, run.config, start_map=run.start.slam_map)
    )
    for callback in (recorder, *subscribers):
        pipeline.subscribe(callback)
    # What the map held before this run grows it.
    start_record = None if run.start is None else run.start.record()
    result = pipeline.run(seq if frames is None else frames, progress=progress)
    root = run.path.resolve()
    extra = {
        "sequence": label if label is not None else str(root),
        "layout": run.layout,
        "preset": run.preset,
        "backend": options.backend,
        "start_map": start_record,
        "localize_only": options.localize_only,
    }
    try:
        left_paths = getattr(seq, "left_paths", None)
        image_names = (
            [
                image_name(left_paths[frame], run.path)
                for frame in keyframe_frame_ids(result).tolist()
            ]
            if left_paths is not None
            else None
        )
        summary = write_outputs(
            result,
            out,
            groundtruth=seq.groundtruth,
            extra=extra,
            config=run.config,
            image_names=image_names,
            records=recorder,
            frame_ms=pipeline.realtime.latency_ms,
            report=options.report,
        )
    except OSError as exc:
        clear_outputs(out)  # the files written before the failure: nothing partial stays
        raise OutputWriteError(f"cannot write results to {out}: {exc}") from None
    return result, summary


def run_sequence(
    sequence: Path, out: Path, options: RunOptions, *, label: str | None = None
) -> dict[str, Any]:
    """Open, run and write one sequence into `out` (earlier results there removed first);
    returns the summary dict (what summary.json holds).

    Raises what `open_run` and `execute_run` raise, before or after `out` is cleared.
    """
    run = open_run(sequence, options)
    clear_outputs(out)
    return execute_run(run, out, label=label)[1]
