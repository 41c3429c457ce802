"""Real-time benchmark: the back end in its own process (parallel mode) against sync mode.

For kitti_seqA, kitti_raw_0001 (real, with traffic) and the street rendered along KITTI 00's
ground truth (`kitti00_config`, cached under `--cache`), each run with the
`kitti` preset (unless `--preset`) in sync mode, in parallel mode and as visual odometry, and
prints one `name[clip,mode] = value unit` line per figure:

- `tracking_fps`: frames / wall time from the first frame to the last frame's pose (what a
  camera streaming at that rate sees; decoding included);
- `run_fps`: frames / wall time of the whole `Pipeline.run`, which also waits for the back end
  to take its last keyframes and runs the final iterations;
- `latency_ms_p50` / `_p95` / `_max`: wall time of each frame's `Pipeline.process`;
- `backend_lag_kf_mean` / `_p95` / `_max`: keyframes sent to the back end and not yet revised,
  after every frame;
- `backend_updates`, `keyframes_per_update_mean`, `update_ms_p50` / `_p95`;
- `ate_m` (after an SE(3) alignment) and, for parallel mode, `ate_ratio_to_sync`.

The back-end process is started and waited for before the clock starts (as a live camera would
give it time). Each configuration runs `--repeats` times; fps is the best run, the rest comes
from the first. With `--busy N` (2 by default) every clip then runs once more in sync and
parallel mode beside N CPU-bound processes (a 2-core machine running two jobs), printing
`busy_run_s`, `busy_run_fps`, the lag and `keyframes_deferred` (back-pressure) for each mode and
`busy_parallel_to_sync_run_time` (target <= 1.0). Not a test: nothing here asserts.

    python benchmarks/realtime.py [--only seqA,raw0001,render00] [--repeats 2] [--frames 0:601]
                                  [--busy 2]
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_report import Figures

from vslam.eval import ate
from vslam.frames import StereoSequence
from vslam.io import open_sequence
from vslam.pipeline.pipeline import Pipeline, PipelineConfig, PipelineResult
from vslam.synthetic.render import cached_sequence
from vslam.synthetic.rig import kitti00_config

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
log = logging.getLogger("bench.realtime")
FIGURES = Figures()


def timed_run(seq: StereoSequence, config: PipelineConfig) -> tuple[PipelineResult, float, float]:
    """One run; returns the result, tracking fps and whole-run fps."""
    pipeline = Pipeline(seq.camera, config)
    if not pipeline.wait_ready():
        raise RuntimeError("the back-end process did not start")
    last = [0.0]

    def on_frame(done: int, total: int) -> None:
        last[0] = time.perf_counter()

    t0 = time.perf_counter()
    result = pipeline.run(seq, on_frame=on_frame)
    wall = time.perf_counter() - t0
    n = len(result.timestamps) + len(result.uninitialized_frames)
    return result, n / (last[0] - t0), n / wall


def _spin(stop: multiprocessing.synchronize.Event) -> None:
    """A CPU-bound process: another job on the machine."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def bench_busy(tag: str, seq: StereoSequence, preset: str, hogs: int) -> None:
    """Sync and parallel mode, each once, beside `hogs` CPU-bound processes."""
    base = PipelineConfig.preset(preset)
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    procs = [ctx.Process(target=_spin, args=(stop,), daemon=True) for _ in range(hogs)]
    for proc in procs:
        proc.start()
    walls: dict[str, float] = {}
    try:
        for mode, parallel in (("sync", False), ("parallel", True)):
            key = f"[{tag},{mode},busy{hogs}]"
            t0 = time.perf_counter()
            result, tracking, run = timed_run(seq, base.with_(parallel=parallel))
            walls[mode] = time.perf_counter() - t0
            rt = result.realtime
            FIGURES.report(f"busy_run_s{key}", walls[mode], "s", summary=True)
            FIGURES.report(f"busy_run_fps{key}", run, "fps", summary=True)
            FIGURES.report(f"busy_tracking_fps{key}", tracking, "fps")
            lag = rt["backend_lag_keyframes"]
            FIGURES.report(f"busy_backend_lag_kf_mean{key}", lag["mean"], "keyframes", summary=True)
            FIGURES.report(f"busy_backend_lag_kf_p95{key}", lag["p95"], "keyframes", summary=True)
            FIGURES.report(f"busy_update_ms_mean{key}", rt["update_ms"]["mean"], "ms")
            FIGURES.report(f"busy_keyframes{key}", len(result.keyframe_indices), "")
            deferred = rt.get("keyframes_deferred", {}).get("total", 0)
            FIGURES.report(f"busy_keyframes_deferred{key}", deferred, "", summary=True)
            if seq.groundtruth is not None:
                gt = seq.groundtruth[result.frame_indices]
                FIGURES.report(
                    f"busy_ate_m{key}", ate(result.world_from_cam, gt, "se3").rmse, "m", True
                )
    finally:
        stop.set()
        for proc in procs:
            proc.join(timeout=10)
    ratio = walls["parallel"] / walls["sync"]
    FIGURES.report(f"busy_parallel_to_sync_run_time[{tag},busy{hogs}]", ratio, "", summary=True)


def bench(tag: str, seq: StereoSequence, preset: str, repeats: int) -> None:
    base = PipelineConfig.preset(preset)
    modes = {
        "sync": base.with_(parallel=False),
        "parallel": base.with_(parallel=True),
        "vo": base.with_(use_backend=False),
    }
    gt = seq.groundtruth
    ates: dict[str, float] = {}
    for mode, config in modes.items():
        runs = [timed_run(seq, config) for _ in range(repeats)]
        result = runs[0][0]
        key = f"[{tag},{mode}]"
        tracking = [r[1] for r in runs]
        FIGURES.report(f"tracking_fps{key}", max(tracking), "fps", summary=True)
        if repeats > 1:
            FIGURES.report(f"tracking_fps_median{key}", statistics.median(tracking), "fps")
        FIGURES.report(f"run_fps{key}", max(r[2] for r in runs), "fps", summary=True)
        rt = result.realtime
        for q in ("p50", "p95", "max"):
            FIGURES.report(f"latency_ms_{q}{key}", rt["latency_ms"][q], "ms", summary=q != "max")
        if mode != "vo":
            for q in ("mean", "p95", "max"):
                lag = rt["backend_lag_keyframes"][q]
                FIGURES.report(f"backend_lag_kf_{q}{key}", lag, "keyframes", summary=q != "p95")
            FIGURES.report(f"backend_updates{key}", rt["backend_updates"], "")
            FIGURES.report(
                f"keyframes_per_update_mean{key}", rt["keyframes_per_update"]["mean"], ""
            )
            FIGURES.report(f"update_ms_p50{key}", rt["update_ms"]["p50"], "ms")
            FIGURES.report(f"update_ms_p95{key}", rt["update_ms"]["p95"], "ms")
            FIGURES.report(f"backend_restarts{key}", rt["backend_restarts"], "")
        FIGURES.report(f"keyframes{key}", len(result.keyframe_indices), "")
        stages = " ".join(f"{k}={v:.1f}" for k, v in sorted(result.timings_ms.items()))
        FIGURES.report(f"stage_ms_per_frame{key}", stages)
        if gt is not None:
            ates[mode] = ate(result.world_from_cam, gt[result.frame_indices], "se3").rmse
            FIGURES.report(f"ate_m{key}", ates[mode], "m", summary=True)
    if "sync" in ates and "parallel" in ates:
        FIGURES.report(
            f"ate_ratio_to_sync[{tag},parallel]", ates["parallel"] / ates["sync"], "", True
        )


def main() -> int:
    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", default="seqA,raw0001,render00")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--preset", default="kitti")
    parser.add_argument("--frames", default=None, help="render00 frames A:B (default: preset's)")
    cache = Path(tempfile.gettempdir()) / "roadsdata" / "cache"
    parser.add_argument("--cache", type=Path, default=cache)
    parser.add_argument(
        "--busy", type=int, default=2, help="CPU-bound processes beside the busy pass (0: none)"
    )
    args = parser.parse_args()
    only = set(args.only.split(","))
    clips = {"seqA": DATA / "kitti_seqA", "raw0001": DATA / "kitti_raw_0001"}
    for tag, path in clips.items():
        if tag not in only:
            continue
        if not path.exists():
            print(f"{tag}: skipped ({path} not present)")
            continue
        bench(tag, open_sequence(path), args.preset, args.repeats)
        if args.busy:
            bench_busy(tag, open_sequence(path), args.preset, args.busy)
    if "render00" in only:
        poses = DATA / "kitti00_gt" / "KITTI_00_gt.txt"
        config = kitti00_config(poses)
        if args.frames is not None:
            a, b = (int(x) for x in args.frames.split(":"))
            config = config.with_(first_frame=a, num_frames=b - a)
        if not poses.exists():
            print(f"render00: skipped ({poses} not present)")
        else:
            seq = open_sequence(cached_sequence(config, args.cache, progress=True))
            bench("render00", seq, args.preset, args.repeats)
            if args.busy:
                bench_busy("render00", seq, args.preset, args.busy)
    FIGURES.print_summary()
    print(f"# cores: {len(os.sched_getaffinity(0))}, numpy {np.__version__}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
