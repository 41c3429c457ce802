"""SLAM benchmark: loop closure, false loops, relocalisation, map reuse, and their cost.

Figures (one `name = value unit` line each, then a summary block):
- there and back on kitti_seqA (forward, then back over every second frame with the exposure
  changed): loops found, where, end-point error and ATE (SE3), with loop closure on and off;
- the rendered loop (`vslam synth --trajectory loop`): ATE as % of the path, on and off;
- false loops on every forward-only sequence at hand (kitti_seqA, kitti_raw_0001 when a reader
  for it exists, the bundled synthetic sample);
- a 5-frame blackout in kitti_seqA: how the first good frame after it is placed (error after an
  SE3 alignment of the whole run, and relative to the last frame before the blackout, against
  ground truth), and whether a new map segment started;
- map reuse: kitti_seqA from frame 10 with the first run's map, largest distance of a pose from
  the first run's pose of the same frame;
- the loop-closing iSAM2 update against a batch LM re-solve of the same graph;
- fps on kitti_seqA with loop closure on and off.

Not a test: nothing here asserts. Needs ../shared/data (skips what is absent).

    python benchmarks/slam.py [--only tab,loop,false,blackout,reuse,fps] [--cache DIR]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

from vslam.eval import ate, endpoint_drift, path_length
from vslam.frames import StereoSequence
from vslam.geometry.se3 import rotation_angle
from vslam.io import open_sequence
from vslam.pipeline import Pipeline, PipelineConfig, PipelineResult
from vslam.pipeline.events import LoopClosed
from vslam.synthetic.render import RenderConfig, cached_sequence
from vslam.synthetic.variants import SequenceVariant, blackout, there_and_back

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITTI_SEQ = DATA / "kitti_seqA"
KITTI_RAW = DATA / "kitti_raw_0001"
SAMPLE = ROOT / "sample_sequences" / "synthetic_circle"
log = logging.getLogger("bench.slam")
SUMMARY: list[str] = []


def report(name: str, value: float | int | str, unit: str = "", summary: bool = True) -> None:
    if isinstance(value, float):
        text = f"{name} = {value:.4g}{(' ' + unit) if unit else ''}"
    else:
        text = f"{name} = {value}{(' ' + unit) if unit else ''}"
    print(text, flush=True)
    if summary:
        SUMMARY.append(text)


def config_for(preset: str, loops: bool) -> PipelineConfig:
    cfg = PipelineConfig.preset(preset)
    return cfg.with_(loops=cfg.loops.with_(enabled=loops, relocalize=loops))


def run(
    seq: StereoSequence, cfg: PipelineConfig, start_map=None
) -> tuple[PipelineResult, Pipeline, float]:
    pipeline = Pipeline(seq.camera, cfg, start_map=start_map)
    t0 = time.perf_counter()
    result = pipeline.run(seq)
    return result, pipeline, time.perf_counter() - t0


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(rotation_angle(R)))


def there_and_back_kitti() -> None:
    if not KITTI_SEQ.exists():
        print(f"there_and_back: skipped ({KITTI_SEQ} not present)")
        return
    seq = there_and_back(open_sequence(KITTI_SEQ))
    gt = seq.groundtruth
    assert gt is not None
    report("tab_frames", len(seq))
    report("tab_path_length", path_length(gt), "m")
    for loops in (False, True):
        key = "[loops]" if loops else "[no_loops]"
        result, pipeline, wall = run(seq, config_for("kitti", loops))
        g = gt[result.frame_indices]
        a = ate(result.world_from_cam, g, "se3")
        end = endpoint_drift(result.world_from_cam, g).error_m
        report(f"tab_ate_se3{key}", a.rmse, "m")
        report(f"tab_endpoint_error{key}", end, "m (last frame relative to the first; <= 0.05)")
        report(f"tab_fps{key}", len(result.statuses) / wall)
        if loops:
            found = [(e.query_index, e.match_index) for e in pipeline.loops]
            forward = [q for q, _ in found if not seq.is_return[q]]
            report("tab_loops_found", len(found))
            report("tab_loops_in_forward_pass", len(forward))
            report("tab_loops", " ".join(f"{q}->{m}" for q, m in found) or "none")
            if pipeline.loops:
                ms = [e.update_ms for e in pipeline.loops]
                report("tab_loop_update_ms_mean", float(np.mean(ms)), "ms")
                report("tab_loop_methods", " ".join(sorted({e.method for e in pipeline.loops})))
                loop_vs_batch(seq)


def loop_vs_batch(seq: StereoSequence) -> None:
    """The first loop-closing update against a batch LM re-solve of the same graph."""
    cfg = config_for("kitti", True)
    pipeline = Pipeline(seq.camera, cfg)
    figures: list[tuple[float, float, int]] = []

    def on_event(event: object) -> None:
        if not isinstance(event, LoopClosed) or figures:
            return
        backend = pipeline.backend
        assert backend is not None
        graph = backend.factor_graph()
        initial = backend.linearization_point()
        params = gtsam.LevenbergMarquardtParams()
        t0 = time.perf_counter()
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        optimizer.optimize()
        batch_ms = 1e3 * (time.perf_counter() - t0)
        figures.append((event.update_ms, batch_ms, optimizer.iterations()))

    pipeline.subscribe(on_event)
    pipeline.run(seq)
    if not figures:
        report("loop_update_vs_batch", "no loop found")
        return
    update_ms, batch_ms, iters = figures[0]
    report("loop_update_isam2_ms", update_ms, "ms (whole loop-closing step)")
    report("loop_update_batch_lm_ms", batch_ms, f"ms ({iters} LM iterations, same graph)")
    report("loop_update_ratio_isam2_to_batch", update_ms / batch_ms, "(target <= 0.2)")


def rendered_loop(cache: Path) -> None:
    """The rendered loop preset (1.1 laps; frames 400.. revisit frames 0..)."""
    config = RenderConfig.preset("loop")
    seq = open_sequence(cached_sequence(config, cache, progress=True))
    gt = seq.groundtruth
    assert gt is not None
    length = path_length(gt)
    report("loop_frames", len(seq))
    report("loop_path_length", length, "m")
    ates = {}
    for loops in (False, True):
        key = "[loops]" if loops else "[no_loops]"
        result, pipeline, wall = run(seq, config_for("synthetic", loops))
        g = gt[result.frame_indices]
        a = ate(result.world_from_cam, g, "se3")
        ates[loops] = a.rmse
        end = endpoint_drift(result.world_from_cam, g).error_m
        report(f"loop_ate{key}", a.rmse, "m")
        report(f"loop_ate_pct_path{key}", 100 * a.rmse / length, "% (target <= 0.2)")
        report(f"loop_endpoint_error{key}", end, "m (last frame relative to the first)")
        report(f"loop_fps{key}", len(result.statuses) / wall)
        if loops:
            found = [(e.query_index, e.match_index) for e in pipeline.loops]
            report("loop_loops_found", len(found))
            report("loop_loops", " ".join(f"{q}->{m}" for q, m in found[:12]) or "none")
    report("loop_ate_ratio_loops_to_off", ates[True] / ates[False], "(target <= 0.5)")


def false_loops() -> None:
    sequences: list[tuple[str, Path, str]] = [
        ("kitti_seqA", KITTI_SEQ, "kitti"),
        ("kitti_raw_0001", KITTI_RAW, "kitti"),
        ("synthetic_circle", SAMPLE, "synthetic"),
    ]
    total = 0
    for name, path, preset in sequences:
        if not path.exists():
            print(f"false_loops[{name}]: skipped ({path} not present)")
            continue
        try:
            seq = open_sequence(path)
        except ValueError as exc:  # SequenceError: no reader for this layout yet
            print(f"false_loops[{name}]: skipped ({exc})")
            continue
        _, pipeline, _ = run(seq, config_for(preset, True))
        report(f"false_loops[{name}]", len(pipeline.loops), f"({len(seq)} frames)")
        total += len(pipeline.loops)
    report("false_loops_total", total, "(target 0)")


def blackout_kitti() -> None:
    if not KITTI_SEQ.exists():
        print(f"blackout: skipped ({KITTI_SEQ} not present)")
        return
    start, count = 25, 5
    seq = blackout(open_sequence(KITTI_SEQ), start, count)
    gt = seq.groundtruth
    assert gt is not None
    result, pipeline, _ = run(seq, config_for("kitti", True))
    rows = {int(f): i for i, f in enumerate(result.frame_indices.tolist())}
    first_good = start + count
    est = result.world_from_cam
    g = gt[result.frame_indices]
    a = ate(est, g, "se3")
    aligned = a.alignment @ est[rows[first_good]]
    report("blackout_status_first_good_frame", result.statuses[rows[first_good]])
    report("blackout_relocalizations", len(pipeline.relocalizations))
    report("blackout_new_segments", result.statuses.count("reinitialized"), "(target 0)")
    err = float(np.linalg.norm(aligned[:3, 3] - gt[first_good][:3, 3]))
    rot = rotation_deg(aligned[:3, :3].T @ gt[first_good][:3, :3])
    report("blackout_first_good_error_aligned", err, "m (after SE3 alignment of the run)")
    report("blackout_first_good_rot_error_aligned", rot, "deg")
    before = start - 1
    rel_est = np.linalg.inv(est[rows[before]]) @ est[rows[first_good]]
    rel_gt = np.linalg.inv(gt[before]) @ gt[first_good]
    report(
        "blackout_gap_error",
        float(np.linalg.norm(rel_est[:3, 3] - rel_gt[:3, 3])),
        f"m (motion from frame {before} to {first_good} against ground truth; target <= 0.1)",
    )
    report(
        "blackout_gap_rot_error", rotation_deg(rel_est[:3, :3].T @ rel_gt[:3, :3]), "deg (<= 0.5)"
    )
    report("blackout_ate_se3", a.rmse, "m")


def map_reuse() -> None:
    if not KITTI_SEQ.exists():
        print(f"map_reuse: skipped ({KITTI_SEQ} not present)")
        return
    base = open_sequence(KITTI_SEQ)
    first, _, _ = run(base, config_for("kitti", True))
    assert first.slam_map is not None
    later = SequenceVariant(base, "from10", np.arange(10, len(base)), base.timestamps[10:])
    for localize_only in (False, True):
        key = "[localize_only]" if localize_only else "[grow]"
        cfg = config_for("kitti", True).with_(localize_only=localize_only)
        slam_map = _copy_map(first)
        second, pipeline, _ = run(later, cfg, start_map=slam_map)
        by_frame = {int(f): i for i, f in enumerate(first.frame_indices.tolist())}
        diffs = []
        for row, f in enumerate(second.frame_indices.tolist()):
            src = int(later.source_index[f])
            diffs.append(
                np.linalg.norm(
                    second.world_from_cam[row][:3, 3] - first.world_from_cam[by_frame[src]][:3, 3]
                )
            )
        report(f"reuse_frames_posed{key}", len(diffs), f"of {len(later)}")
        report(f"reuse_max_pose_diff{key}", float(np.max(diffs)), "m (target <= 0.1)")
        report(f"reuse_median_pose_diff{key}", float(np.median(diffs)), "m")
        report(f"reuse_first_posed_frame{key}", int(later.source_index[second.frame_indices[0]]))
        report(f"reuse_keyframes_added{key}", len(second.keyframe_indices))


def _copy_map(result: PipelineResult):
    """A fresh copy of a run's map through its saved form (what `--map` loads)."""
    from vslam.map.reuse import load_slam_map
    from vslam.mapio import save_map

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "map.npz"
        save_map(path, result, config=PipelineConfig.preset("kitti"))
        return load_slam_map(path, result.camera).slam_map


def fps_kitti() -> None:
    if not KITTI_SEQ.exists():
        print(f"fps: skipped ({KITTI_SEQ} not present)")
        return
    seq = open_sequence(KITTI_SEQ)
    fps = {}
    for loops in (False, True):
        best = 0.0
        for _ in range(2):
            result, _, wall = run(seq, config_for("kitti", loops))
            best = max(best, len(result.statuses) / wall)
        fps[loops] = best
        report(f"kitti_seqA_fps{'[loops]' if loops else '[no_loops]'}", best, "(best of 2)")
    report("kitti_seqA_fps_loops_vs_off", fps[True] / fps[False], "(target >= 0.85)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="tab,loop,false,blackout,reuse,fps")
    parser.add_argument(
        "--cache",
        type=Path,
        default=Path(tempfile.gettempdir()) / "vslam-bench-cache",
        help="where rendered sequences are kept between runs",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    parts = set(args.only.split(","))
    if "tab" in parts:
        there_and_back_kitti()
    if "loop" in parts:
        rendered_loop(args.cache)
    if "false" in parts:
        false_loops()
    if "blackout" in parts:
        blackout_kitti()
    if "reuse" in parts:
        map_reuse()
    if "fps" in parts:
        fps_kitti()
    print("\n# summary")
    for text in SUMMARY:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
