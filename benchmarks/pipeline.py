"""Whole-pipeline benchmark: accuracy and speed on kitti_seqA and on rendered synthetic circles.

Every run goes through `Pipeline.run(sequence)`, so image decoding is included in the timings.
`fps` is frames / wall time of that call (it includes the final back-end iterations);
`pipeline_fps` is the figure the pipeline reports itself (`PipelineResult.fps`). Each
configuration is run `--repeats` times: fps is the best run (the median is printed too), the
per-stage timings come from that best run, accuracy comes from the first run, and the
trajectories of the repeated runs are compared to check the runs are deterministic.

Prints one `name = value unit` line per figure, then a summary block. Not a test: nothing here
asserts timings.

    python benchmarks/pipeline.py [--repeats 3] [--synthetic-frames 120] [--only kitti|synthetic]
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vslam.eval import ate, endpoint_drift, kitti_drift, path_length
from vslam.frames import StereoSequence
from vslam.io import open_sequence
from vslam.pipeline.pipeline import Pipeline, PipelineConfig, PipelineResult
from vslam.synthetic.render import RenderConfig, write_sequence

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITTI_SEQ = DATA / "kitti_seqA"
SAMPLE = ROOT / "sample_sequences" / "synthetic_circle"
STAGES = ("decode", "detect", "stereo", "track", "ransac", "local_map", "total", "backend", "loops")
log = logging.getLogger("bench.pipeline")

SUMMARY: list[str] = []


def line(name: str, value: float | int | str, unit: str = "") -> str:
    if isinstance(value, bool | str):
        text = str(value)
    elif isinstance(value, int | np.integer):
        text = str(int(value))
    else:
        text = f"{value:.4g}"
    return f"{name} = {text}{(' ' + unit) if unit else ''}"


def report(name: str, value: float | int | str, unit: str = "", summary: bool = False) -> None:
    text = line(name, value, unit)
    print(text, flush=True)
    if summary:
        SUMMARY.append(text)


@dataclass
class Runs:
    """Repeated runs of one configuration on one sequence."""

    first: PipelineResult
    best: PipelineResult
    fps: list[float]  # frames / wall time of Pipeline.run, per run
    identical: bool  # every run's trajectory bit-identical to the first run's
    max_pose_diff: float  # largest |difference| of any pose entry from the first run


def run_repeated(sequence: StereoSequence, config: PipelineConfig, repeats: int) -> Runs:
    results: list[PipelineResult] = []
    fps: list[float] = []
    for _ in range(repeats):
        pipeline = Pipeline(sequence.camera, config)
        t0 = time.perf_counter()
        result = pipeline.run(sequence)
        wall = time.perf_counter() - t0
        results.append(result)
        fps.append(len(result.statuses) / wall)
    first = results[0]
    identical = True
    max_diff = 0.0
    for r in results[1:]:
        same_shape = r.world_from_cam.shape == first.world_from_cam.shape
        if not same_shape:
            identical = False
            max_diff = float("inf")
            continue
        identical &= bool(np.array_equal(r.world_from_cam, first.world_from_cam))
        identical &= bool(np.array_equal(r.landmarks, first.landmarks))
        identical &= r.statuses == first.statuses
        max_diff = max(max_diff, float(np.max(np.abs(r.world_from_cam - first.world_from_cam))))
    best = results[int(np.argmax(fps))]
    return Runs(first, best, fps, identical, max_diff)


def track_length(result: PipelineResult) -> float:
    """Mean number of keyframes observing a landmark of the final map."""
    slam_map = result.slam_map
    if slam_map is None or not slam_map.landmarks.observers:
        return 0.0
    return float(np.mean([len(v) for v in slam_map.landmarks.observers.values()]))


def report_timing(tag: str, runs: Runs, key: str) -> None:
    best = max(runs.fps)
    report(f"{tag}_fps{key}", best, summary=True)
    report(f"{tag}_fps_median{key}", statistics.median(runs.fps))
    report(f"{tag}_fps_runs{key}", " ".join(f"{f:.1f}" for f in runs.fps))
    report(f"{tag}_pipeline_fps{key}", runs.best.fps)
    for stage in STAGES:
        report(f"{tag}_ms_{stage}{key}", runs.best.timings_ms.get(stage, 0.0), "ms/frame")
    report(f"{tag}_deterministic{key}", "yes" if runs.identical else "NO")
    report(f"{tag}_max_pose_diff_between_runs{key}", runs.max_pose_diff)


def kitti(repeats: int) -> None:
    print(f"# kitti_seqA: {KITTI_SEQ}", flush=True)
    if not KITTI_SEQ.exists():
        print(f"kitti_seqA: skipped ({KITTI_SEQ} not present)", flush=True)
        return
    seq = open_sequence(KITTI_SEQ)
    gt = seq.groundtruth
    assert gt is not None, "kitti_seqA has ground truth"
    report("kitti_seqA_frames", len(seq))
    report("kitti_seqA_image_size", f"{seq.camera.width}x{seq.camera.height}", "px")
    report("kitti_seqA_path_length", path_length(gt), "m")
    variants = [(p, b, True) for p in ("kitti", "kitti_accurate") for b in (True, False)]
    variants.append(("kitti", True, False))
    for preset, use_backend, local_map in variants:
        key = f"[{preset}]" if use_backend else f"[{preset},no_backend]"
        if not local_map:
            key = f"[{preset},no_local_map]"
        print(f"# kitti_seqA {key}: {repeats} runs", flush=True)
        config = PipelineConfig.preset(preset).with_(use_backend=use_backend)
        if not local_map:
            fe = config.frontend
            config = config.with_(frontend=fe.with_(local_map=fe.local_map.with_(enabled=False)))
        runs = run_repeated(seq, config, repeats)
        r = runs.first
        a = ate(r.world_from_cam, gt, "se3")
        e = endpoint_drift(r.world_from_cam, gt, "se3")
        k = kitti_drift(r.world_from_cam, gt)
        report(f"kitti_seqA_ate_rmse{key}", a.rmse, "m", summary=True)
        report(f"kitti_seqA_ate_pct_path{key}", 100.0 * a.rmse / path_length(gt), "%", summary=True)
        report(f"kitti_seqA_endpoint_drift{key}", e.error_m, "m", summary=True)
        report(f"kitti_seqA_endpoint_drift_pct{key}", e.error_pct, "%", summary=True)
        report(f"kitti_seqA_endpoint_rot_error{key}", e.rot_error_deg, "deg")
        lengths = "/".join(f"{x:g}" for x in k.lengths_used)
        report(
            f"kitti_seqA_kitti_drift{key}",
            k.trans_pct,
            f"% (segments {lengths} m{', fallback lengths' if k.fallback else ''})",
        )
        report(f"kitti_seqA_kitti_rot_drift{key}", k.rot_deg_per_m, "deg/m")
        report(f"kitti_seqA_frames{key}", len(r.statuses))
        report(f"kitti_seqA_keyframes{key}", len(r.keyframe_indices), summary=True)
        report(f"kitti_seqA_landmarks{key}", len(r.landmark_ids), summary=True)
        report(f"kitti_seqA_lost_frames{key}", len(r.lost_frames), summary=True)
        report(
            f"kitti_seqA_track_length{key}",
            track_length(r),
            "keyframes per landmark",
            summary=True,
        )
        report_timing("kitti_seqA", runs, key)


def synthetic_run(tag: str, seq: StereoSequence, radius: float | None, repeats: int) -> Runs:
    gt = seq.groundtruth
    assert gt is not None, f"{tag} has ground truth"
    runs = run_repeated(seq, PipelineConfig.preset("synthetic"), repeats)
    r = runs.first
    a = ate(r.world_from_cam, gt, "se3")
    report(f"{tag}_frames", len(r.statuses))
    report(f"{tag}_path_length", path_length(gt), "m")
    report(f"{tag}_ate_rmse", a.rmse, "m", summary=True)
    if radius is not None:
        report(f"{tag}_ate_pct_radius", 100.0 * a.rmse / radius, "% (target <= 1 %)", summary=True)
    report(f"{tag}_ate_pct_path", 100.0 * a.rmse / path_length(gt), "%")
    e = endpoint_drift(r.world_from_cam, gt, "se3")
    report(f"{tag}_endpoint_drift", e.error_m, "m")
    report(f"{tag}_keyframes", len(r.keyframe_indices))
    report(f"{tag}_landmarks", len(r.landmark_ids))
    report(f"{tag}_lost_frames", len(r.lost_frames), summary=True)
    report(f"{tag}_reinitialized_frames", r.statuses.count("reinitialized"))
    report_timing(tag, runs, "")
    return runs


def synthetic(repeats: int, num_frames: int) -> None:
    with tempfile.TemporaryDirectory(prefix="vslam_bench_") as tmp:
        for frames in (num_frames, int(round(num_frames * 1.5))):
            config = RenderConfig(num_frames=frames, turns=1.0).resized(320, 240)
            out = Path(tmp) / f"circle_{frames}"
            print(
                f"# synthetic_circle: rendering {frames} frames, one full turn, "
                f"{config.width}x{config.height}, radius {config.radius} m",
                flush=True,
            )
            t0 = time.perf_counter()
            write_sequence(config, out)
            report("synthetic_circle_render_time", time.perf_counter() - t0, "s")
            seq = open_sequence(out)
            runs = synthetic_run("synthetic_circle", seq, config.radius, repeats)
            r = runs.first
            failed = bool(r.lost_frames) or "reinitialized" in r.statuses
            if not failed:
                break
            print(
                f"synthetic_circle: tracking failed with {frames} frames for a full turn; "
                "retrying with more frames",
                flush=True,
            )
            SUMMARY[:] = [t for t in SUMMARY if not t.startswith("synthetic_circle_")]
    print(f"# bundled sample: {SAMPLE}", flush=True)
    if not SAMPLE.exists():
        print(f"synthetic_sample: skipped ({SAMPLE} not present)", flush=True)
        return
    seq = open_sequence(SAMPLE)
    # The sample is a quarter circle of the default 2 m radius (see its README.md).
    synthetic_run("synthetic_sample", seq, RenderConfig().radius, repeats)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3, help="timing runs per configuration")
    parser.add_argument(
        "--synthetic-frames",
        type=int,
        default=120,
        help="frames for the full synthetic circle (1.5x is tried if it fails)",
    )
    parser.add_argument("--only", choices=["kitti", "synthetic"], default=None)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    load = os.getloadavg()
    report("cpu_count", os.cpu_count() or 0)
    report("affinity_cpus", len(os.sched_getaffinity(0)))
    report("loadavg_1_5_15_start", " ".join(f"{x:.2f}" for x in load))
    report("cv2_num_threads", cv2.getNumThreads())
    report("cv2_version", cv2.__version__)
    t0 = time.perf_counter()
    if args.only in (None, "kitti"):
        kitti(args.repeats)
    if args.only in (None, "synthetic"):
        synthetic(args.repeats, args.synthetic_frames)
    report("benchmark_wall_time", time.perf_counter() - t0, "s")
    report("loadavg_1_5_15_end", " ".join(f"{x:.2f}" for x in os.getloadavg()))
    print("\n# summary", flush=True)
    SUMMARY.insert(0, line("loadavg_1_5_15_start", " ".join(f"{x:.2f}" for x in load)))
    for text in SUMMARY:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
