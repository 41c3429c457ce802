"""Roads benchmark: metric scale on straights and in turns, with and without a disparity offset.

Runs the pipeline (`kitti` preset unless `--preset`) on
- `render00`: the street rendered along KITTI 00's ground truth (`kitti00_config`,
  frames 0-600 unless `--frames A:B`; KITTI camera, baseline, 10 Hz, its four 90-degree turns),
- `seqA`: kitti_seqA (real, almost straight),
- each of them with a disparity offset injected (`vslam.synthetic.variants.disparity_offset`:
  `-1px` shifts the right images 1 px to the right, every disparity 1 px too small, the
  calibration error measured on a held-out clip; `+1px` the other way),
- `raw0001`: kitti_raw_0001 (path length and fps only; its agreement with `vslam sfm` is
  printed by its own benchmark).

Figures per run, one `name[run] = value unit` line each: ATE after an SE(3) and a Sim(3)
alignment, the Sim(3) scale, the path-length error, RPE per frame, the median per-frame
translation error ||t_est - t_gt|| / ||t_gt|| and step-length ratio |t_est| / |t_gt| - 1 on the
straights and in the turns separately, with the number of frame pairs of each class
(`vslam.eval.turns`: a turn at a true yaw rate of at least 10 deg/s, a straight at most 3 deg/s),
the KITTI segment drift (% and deg/m; on a path shorter than 100 m the devkit lengths do not fit
and the lengths used, 10-80 % of the path, are printed), and fps (frames / wall time of
`Pipeline.run`, rendering excluded: renders are cached under `--cache`).

Not a test: nothing here asserts. Needs ../shared/data (skips what is absent).

    python benchmarks/roads.py [--only render00,seqA,raw0001] [--offsets -1,1] [--frames 0:601]
        [--cache DIR] [--preset kitti]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vslam.eval import ate, kitti_drift, path_length, rpe
from vslam.eval.turns import STRAIGHT_DEG_S, TURN_DEG_S, frame_motion_errors, split_by_turns
from vslam.frames import StereoSequence
from vslam.io import open_sequence
from vslam.pipeline import Pipeline, PipelineConfig
from vslam.synthetic.render import cached_sequence
from vslam.synthetic.rig import kitti00_config
from vslam.synthetic.variants import disparity_offset

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITTI_SEQ = DATA / "kitti_seqA"
KITTI_RAW = DATA / "kitti_raw_0001"
log = logging.getLogger("bench.roads")
SUMMARY: list[str] = []


def report(name: str, value: float | int | str, unit: str = "", summary: bool = False) -> None:
    text = f"{name} = {value:.4g}" if isinstance(value, float) else f"{name} = {value}"
    text += f" {unit}" if unit else ""
    print(text, flush=True)
    if summary:
        SUMMARY.append(text)


def evaluate_run(tag: str, seq: StereoSequence, preset: str, truth: bool = True) -> None:
    """Run the pipeline on `seq` and print every figure of the run `tag` (only path length and
    fps without `truth`, or when `seq` has no ground truth)."""
    pipeline = Pipeline(seq.camera, PipelineConfig.preset(preset))
    t0 = time.perf_counter()
    result = pipeline.run(seq)
    wall = time.perf_counter() - t0
    key = f"[{tag}]"
    report(f"frames{key}", len(result.statuses), f"({len(result.lost_frames)} lost)")
    report(f"fps{key}", len(result.statuses) / wall, summary=True)
    est = result.world_from_cam
    if seq.groundtruth is None or not truth:
        report(f"path_length_est{key}", path_length(est), "m (no ground truth)", summary=True)
        return
    gt = seq.groundtruth[result.frame_indices]
    times = np.asarray(seq.timestamps, dtype=np.float64)[result.frame_indices]
    gt_length = path_length(gt)
    se3, sim3 = ate(est, gt, "se3"), ate(est, gt, "sim3")
    report(f"path_length_gt{key}", gt_length, "m")
    report(f"ate_se3{key}", se3.rmse, "m", summary=True)
    report(f"ate_sim3{key}", sim3.rmse, "m", summary=True)
    report(f"sim3_scale{key}", sim3.scale, "(gt / est; < 1: the estimate is too long)")
    report(f"path_length_error{key}", 100 * (path_length(est) / gt_length - 1), "%", summary=True)
    r = rpe(est, gt, 1, "frames")
    report(f"rpe{key}", r.trans_rmse, f"m/frame, {r.rot_rmse:.4f} deg/frame")
    split = split_by_turns(frame_motion_errors(est, gt, times))
    report(
        f"frame_pairs{key}",
        split.num_pairs,
        f"({split.num_straight} straight, {split.num_turn} turn)",
    )
    report(f"trans_err_straight{key}", 100 * split.straight_error, "% (median)", summary=True)
    report(f"trans_err_turn{key}", 100 * split.turn_error, "% (median)", summary=True)
    report(f"step_ratio_straight{key}", 100 * split.straight_step_ratio, "% (median, signed)")
    report(f"step_ratio_turn{key}", 100 * split.turn_step_ratio, "% (median, signed)")
    report(f"trans_err_all{key}", 100 * split.all_error, "% (median, every moving pair)")
    drift = kitti_drift(est, gt)
    lengths = " ".join(f"{x:g}" for x in drift.lengths_used) or "none"
    note = "devkit lengths" if not drift.fallback else "path too short for 100 m: fallback"
    report(f"kitti_drift{key}", drift.trans_pct, "%", summary=True)
    report(f"kitti_drift_rot{key}", drift.rot_deg_per_m, "deg/m", summary=True)
    report(f"kitti_drift_segments{key}", drift.num_segments, f"({note}, lengths {lengths} m)")


def offsets_of(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def run_with_offsets(tag: str, seq: StereoSequence, offsets: list[float], preset: str) -> None:
    evaluate_run(tag, seq, preset)
    for px in offsets:
        evaluate_run(f"{tag}+disp{px:+g}px", disparity_offset(seq, px), preset)


def rendered(frames: str | None, cache: Path, offsets: list[float], preset: str) -> None:
    poses = DATA / "kitti00_gt" / "KITTI_00_gt.txt"
    if not poses.exists():
        print(f"render00: skipped ({poses} not present)")
        return
    config = kitti00_config(poses)
    if frames is not None:
        a, b = (int(x) for x in frames.split(":"))
        config = config.with_(first_frame=a, num_frames=b - a)
    t0 = time.perf_counter()
    seq = open_sequence(cached_sequence(config, cache, progress=True))
    report(
        "render00_frames",
        len(seq),
        f"(KITTI 00 frames {config.first_frame}..{config.first_frame + len(seq) - 1}; "
        f"rendered or read in {time.perf_counter() - t0:.0f} s)",
    )
    run_with_offsets("render00", seq, offsets, preset)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="render00,seqA,raw0001")
    parser.add_argument("--offsets", default="-1,1", help="disparity offsets, pixels")
    parser.add_argument("--frames", default=None, help="A:B, frames A..B-1 of KITTI 00")
    parser.add_argument("--preset", default="kitti", help="pipeline preset")
    cache = Path(tempfile.gettempdir()) / "roadsdata" / "cache"
    parser.add_argument("--cache", type=Path, default=cache, help="rendered streets kept here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    parts, offsets = set(args.only.split(",")), offsets_of(args.offsets)
    report(
        "turn_threshold", TURN_DEG_S, f"deg/s (true yaw rate; straight <= {STRAIGHT_DEG_S:g} deg/s)"
    )
    if "render00" in parts:
        rendered(args.frames, args.cache, offsets, args.preset)
    if "seqA" in parts:
        if KITTI_SEQ.exists():
            run_with_offsets("seqA", open_sequence(KITTI_SEQ), offsets, args.preset)
        else:
            print(f"seqA: skipped ({KITTI_SEQ} not present)")
    if "raw0001" in parts:
        if KITTI_RAW.exists():
            # its agreement with `vslam sfm` (and with oxts) is another benchmark's
            evaluate_run("raw0001", open_sequence(KITTI_RAW), args.preset, truth=False)
        else:
            print(f"raw0001: skipped ({KITTI_RAW} not present)")
    print("\n# summary")
    for text in SUMMARY:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
