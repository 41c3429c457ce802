"""Front-end cost benchmark: per-stage ms per frame of `StereoTracker.process` on KITTI clips.

Frames are decoded before the timed loop (decoding is the reader's cost, not the tracker's), the
tracker runs with the front end of the `kitti` pipeline preset (as `Pipeline` makes it), and the
mean of each stage of `FrameResult.timings_ms` is printed with the part of `total` in no stage
("other"), and the CPU time per frame. Optionally a cProfile of the loop, the
OpenCV thread count to run with, and the poses / mover counts written to a file so two versions
can be compared for identical output.

    python benchmarks/frontend.py [--clips kitti_seqA,kitti_raw_0001] [--threads N]
        [--repeat R] [--profile N] [--save out.npz] [--compare ref.npz]
"""

from __future__ import annotations

import argparse
import cProfile
import logging
import pstats
import time
from pathlib import Path

import cv2
import numpy as np

from vslam.frames import StereoFrame
from vslam.frontend import StereoTracker
from vslam.frontend.result import FrameResult
from vslam.io import open_sequence
from vslam.pipeline.pipeline import PipelineConfig

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
STAGES = ("detect", "stereo", "track", "ransac", "local_map", "movers")
log = logging.getLogger("bench.frontend")


def report(name: str, value: float | int | str, unit: str = "") -> None:
    """One `name = value unit` line."""
    text = value if isinstance(value, str) else f"{value:.4g}"
    print(f"{name} = {text}{(' ' + unit) if unit else ''}", flush=True)


def run_clip(
    frames: list[StereoFrame], tracker: StereoTracker
) -> tuple[list[FrameResult], float, float]:
    """Every frame through the tracker; the results, the wall time and the CPU time, s.

    The CPU time (every thread of the process) is the steadier figure on a shared machine.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    results = [tracker.process(f) for f in frames]
    return results, time.perf_counter() - t0, time.process_time() - c0


def summary(name: str, results: list[FrameResult], wall: float, cpu: float) -> dict[str, float]:
    """Print and return the mean ms per frame of each stage, `other` and `total`."""
    n = len(results)
    means = {s: sum(r.timings_ms.get(s, 0.0) for r in results) / n for s in STAGES}
    means["total"] = sum(r.timings_ms["total"] for r in results) / n
    means["other"] = means["total"] - sum(means[s] for s in STAGES)
    for key, val in means.items():
        report(f"{name}.{key}", val, "ms")
    report(f"{name}.wall_per_frame", wall / n * 1e3, "ms")
    report(f"{name}.cpu_per_frame", cpu / n * 1e3, "ms")
    frames_with = sum(1 for r in results if r.moving_objects)
    ids = {o.object_id for r in results for o in r.moving_objects}
    report(f"{name}.mover_objects", len(ids))
    report(f"{name}.frames_with_movers", frames_with)
    report(f"{name}.keyframes", sum(r.is_keyframe for r in results))
    return means


def fingerprint(results: list[FrameResult]) -> dict[str, np.ndarray]:
    """Arrays that two identical runs share: poses, inlier counts, mover ids and points."""
    poses = np.stack(
        [np.full((4, 4), np.nan) if r.world_from_cam is None else r.world_from_cam for r in results]
    )
    inl = np.array([r.num_inliers for r in results])
    movers = np.array(
        [(r.index, o.object_id, o.num_points) for r in results for o in r.moving_objects]
    ).reshape(-1, 3)
    return {"poses": poses, "inliers": inl, "movers": movers}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clips", default="kitti_seqA,kitti_raw_0001")
    ap.add_argument("--data", type=Path, default=DATA, help="folder of the clips")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads before the run")
    ap.add_argument("--repeat", type=int, default=1, help="runs per clip (shows the least CPU)")
    ap.add_argument("--profile", type=int, default=0, help="print the top N cProfile entries")
    ap.add_argument("--save", type=Path, default=None, help="write the fingerprint (.npz)")
    ap.add_argument("--compare", type=Path, default=None, help="compare with a saved fingerprint")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    report("cv2_threads", cv2.getNumThreads())
    saved: dict[str, np.ndarray] = {}
    ref = dict(np.load(args.compare)) if args.compare else {}
    for clip in args.clips.split(","):
        seq = open_sequence(args.data / clip)
        frames = list(seq)
        best: tuple[list[FrameResult], float, float] | None = None
        prof = cProfile.Profile(time.process_time) if args.profile else None
        for _ in range(args.repeat):
            tracker = StereoTracker(seq.camera, PipelineConfig.preset("kitti").frontend)
            if prof is not None:
                prof.enable()
            out = run_clip(frames, tracker)
            if prof is not None:
                prof.disable()
            if best is None or out[2] < best[2]:
                best = out
        assert best is not None
        summary(clip, *best)
        fp = fingerprint(best[0])
        for key, val in fp.items():
            saved[f"{clip}.{key}"] = val
            if f"{clip}.{key}" in ref:
                old = ref[f"{clip}.{key}"]
                same = old.shape == val.shape and np.array_equal(old, val, equal_nan=True)
                diff = "" if same or old.shape != val.shape else f" max {np.nanmax(abs(old - val))}"
                report(f"{clip}.same_{key}", f"{same}{diff}")
        if prof is not None:
            pstats.Stats(prof).sort_stats("cumulative").print_stats(args.profile)
            pstats.Stats(prof).sort_stats("tottime").print_stats(args.profile)
    if args.save:
        np.savez(args.save, **saved)


if __name__ == "__main__":
    main()
