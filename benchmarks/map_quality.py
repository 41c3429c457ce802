"""Map-quality benchmark: how long landmarks live, and what the map costs the back end.

For kitti_seqA, kitti_raw_0001 (real), the street rendered along KITTI 00's ground truth
(frames 0-600 by default, cached under `--cache`) and the rendered loop (`RenderConfig.preset
("loop")`), each run in sync mode with the `kitti` preset (the loop with `synthetic`), prints one
`name[clip] = value unit` line per figure:

- `keyframes_per_landmark_mean`: mean number of keyframes observing a landmark (from the SLAM
  map's keyframes, as `map.npz`'s `slam_obs_landmark_ids` holds them);
- `landmarks_seen_3plus_pct`: share of landmarks observed by 3 keyframes or more;
- `landmarks_per_keyframe`: map landmarks / keyframes; `observations_per_keyframe`;
- `frames_local_map` / `frames_klt`: frames whose pose came from local-map tracking by
  projection / from KLT tracking (every tracked frame is KLT until local-map tracking lands);
- `backend_ms_per_keyframe`: back-end wall time per keyframe in sync mode (one process, so on
  a quiet machine close to its CPU time);
- `ate_m` (SE(3)) where there is ground truth.

Each clip runs twice (`[clip,first]`, `[clip,confirmed]`): with the preset, where every
landmark enters the graph and the map at its first sighting, and with
`BackendConfig.confirm_keyframes=2`, where a landmark enters once a second keyframe sees it and
is culled when none does (ORB-SLAM's map-point culling; `--no-before` skips the first).

Not a test: nothing here asserts.

    python benchmarks/map_quality.py [--only seqA,raw0001,street,loop] [--frames 0:601]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
from bench_report import Figures

from vslam.eval import ate
from vslam.frames import StereoSequence
from vslam.io import open_sequence
from vslam.pipeline.pipeline import Pipeline, PipelineConfig, PipelineResult
from vslam.synthetic.render import RenderConfig, cached_sequence
from vslam.synthetic.rig import kitti00_config

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
FIGURES = Figures()


def track_lengths(result: PipelineResult) -> np.ndarray:
    """(L,) number of keyframes observing each landmark that some keyframe observes, from the
    SLAM map's keyframes (what `map.npz`'s `slam_obs_landmark_ids` holds)."""
    slam_map = result.slam_map
    assert slam_map is not None, "the run kept no SLAM map"
    seen: Counter[int] = Counter()
    for kf_id in slam_map.keyframe_ids:
        seen.update(np.unique(np.asarray(slam_map.keyframes[kf_id].landmark_ids)).tolist())
    return np.array(list(seen.values()), dtype=np.int64)


def bench(tag: str, seq: StereoSequence, preset: str, before: bool) -> None:
    """Run `seq` with the pipeline preset (`[clip,first]`: every landmark enters the graph
    and the map at its first sighting), and with landmarks that wait for a second keyframe
    and are culled when none sees them (`[clip,confirmed]`: `confirm_keyframes=2`)."""
    for variant in ("first", "confirmed") if before else ("confirmed",):
        config = PipelineConfig.preset(preset)
        if variant == "confirmed":
            config = config.with_(backend=config.backend.with_(confirm_keyframes=2))
        _bench(f"{tag},{variant}", seq, config)


def _bench(tag: str, seq: StereoSequence, config: PipelineConfig) -> None:
    result = Pipeline(seq.camera, config).run(seq)
    key = f"[{tag}]"
    lengths = track_lengths(result)
    observed = lengths
    keyframes = len(result.keyframe_indices)
    FIGURES.report(f"keyframes{key}", keyframes, summary=True)
    FIGURES.report(f"landmarks{key}", len(result.landmark_ids), summary=True)
    FIGURES.report(
        f"keyframes_per_landmark_mean{key}",
        float(observed.mean()) if observed.size else 0,
        summary=True,
    )
    share = 100.0 * float((observed >= 3).mean()) if observed.size else 0.0
    FIGURES.report(f"landmarks_seen_3plus_pct{key}", share, "%", summary=True)
    FIGURES.report(
        f"landmarks_per_keyframe{key}", len(result.landmark_ids) / max(keyframes, 1), summary=True
    )
    obs = sum(len(ids) for ids, _ in result.keyframe_observations.values())
    FIGURES.report(f"observations_per_keyframe{key}", obs / max(keyframes, 1), summary=True)
    tracked = sum(s in ("tracking", "relocalized") for s in result.statuses)
    FIGURES.report(f"frames_local_map{key}", 0)  # no local-map tracking by projection yet
    FIGURES.report(f"frames_klt{key}", tracked, summary=True)
    frames = len(result.statuses) + len(result.uninitialized_frames)
    backend_ms = result.timings_ms.get("backend", 0.0) * frames
    FIGURES.report(
        f"backend_ms_per_keyframe{key}", backend_ms / max(keyframes, 1), "ms", summary=True
    )
    if seq.groundtruth is not None:
        gt = seq.groundtruth[result.frame_indices]
        FIGURES.report(f"ate_m{key}", ate(result.world_from_cam, gt, "se3").rmse, "m", summary=True)


def main() -> int:
    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", default="seqA,raw0001,street,loop")
    parser.add_argument("--frames", default="0:601", help="street frames A:B")
    cache = Path(tempfile.gettempdir()) / "roadsdata" / "cache"
    parser.add_argument("--cache", type=Path, default=cache)
    parser.add_argument(
        "--no-before",
        dest="before",
        action="store_false",
        help="skip the run with every landmark entering at its first sighting",
    )
    args = parser.parse_args()
    only = set(args.only.split(","))
    for tag, name in (("seqA", "kitti_seqA"), ("raw0001", "kitti_raw_0001")):
        if tag in only:
            path = DATA / name
            if not path.exists():
                print(f"{tag}: skipped ({path} not present)")
                continue
            bench(tag, open_sequence(path), "kitti", args.before)
    if "street" in only:
        poses = DATA / "kitti00_gt" / "KITTI_00_gt.txt"
        if not poses.exists():
            print(f"street: skipped ({poses} not present)")
        else:
            a, b = (int(x) for x in args.frames.split(":"))
            config = kitti00_config(poses).with_(first_frame=a, num_frames=b - a)
            seq = open_sequence(cached_sequence(config, args.cache, progress=True))
            bench("street", seq, "kitti", args.before)
    if "loop" in only:
        seq = open_sequence(cached_sequence(RenderConfig.preset("loop"), args.cache, True))
        bench("loop", seq, "synthetic", args.before)
    FIGURES.print_summary()
    return 0


if __name__ == "__main__":
    sys.exit(main())
