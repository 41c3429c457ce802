"""kitti_raw_0001 (KITTI raw, no ground truth): vslam against pycolmap SfM of its left images.

    python benchmarks/kitti_raw.py [--frames 108] [--sfm-step 1] [--cache /tmp/rawdata/cache]

Runs the pipeline (`kitti` preset) on the first `--frames` stereo frames and `vslam.sfm.run_sfm`
(sequential matching, one shared camera, the first-pair tests relaxed for forward motion) on
every `--sfm-step`-th of their left images, maps
the SfM camera centres onto vslam's by a Sim(3) and prints: frames, keyframes, lost frames, fps,
path length, registered images, the RMS and max position difference (metres and % of the path)
and the Sim(3) scale (metres per SfM unit: SfM has no scale, so only the shape is compared).

The SfM reconstruction is cached in `--cache`/kitti_raw_0001_f<frames>_s<step>/ (the image
links in images/, the run_sfm output in sfm/) and reused while its image list and options
match, so reruns only cost the pipeline. Prints one `name = value unit` line per figure.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from vslam.eval import sfm_agreement
from vslam.io import open_sequence
from vslam.io.kitti_raw import KittiRawSequence
from vslam.pipeline.pipeline import Pipeline, PipelineConfig
from vslam.sfm import run_sfm

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "kitti_raw_0001"
SFM_OPTIONS: dict[str, Any] = {
    "matching": "sequential",
    "camera_mode": "single",
    "max_image_size": 1600,
    "max_num_features": 8192,
    # every image pair of a car driving straight moves forward: COLMAP's defaults (0.95, 16 deg)
    # find a first pair on the whole clip only by chance, on 20 frames never
    "init_max_forward_motion": 1.0,
    "init_min_tri_angle_deg": 4.0,
    "seed": 0,
}
log = logging.getLogger("bench.kitti_raw")


def report(name: str, value: float | int, unit: str = "") -> None:
    text = f"{value:.4g}" if isinstance(value, float) else str(value)
    print(f"{name} = {text}{(' ' + unit) if unit else ''}", flush=True)


def cached_sfm(seq: KittiRawSequence, step: int, cache: Path) -> tuple[Path, dict[str, Any]]:
    """The run_sfm output folder for every `step`-th left image of `seq` (run when not cached)."""
    folder = cache / f"kitti_raw_0001_f{len(seq)}_s{step}"
    images, out = folder / "images", folder / "sfm"
    chosen = seq.left_paths[::step]
    names = [p.name for p in chosen]
    summary_path = out / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        options = summary.get("options", {})
        same = summary.get("images") == names and all(
            options.get(k, summary.get(k)) == v for k, v in SFM_OPTIONS.items()
        )
        if same and summary.get("status") in ("complete", "incomplete"):
            log.info("reusing the SfM reconstruction in %s", out)
            return out, summary
    images.mkdir(parents=True, exist_ok=True)
    for old in images.iterdir():
        old.unlink()
    for p in chosen:
        os.symlink(p.resolve(), images / p.name)
    log.info("running SfM on %d images into %s", len(chosen), out)
    return out, run_sfm(images, out, **SFM_OPTIONS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=None, help="first N frames (default all)")
    parser.add_argument("--sfm-step", type=int, default=1, help="SfM on every k-th left image")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/rawdata/cache"))
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument(
        "--confirm-keyframes",
        type=lambda text: [int(v) for v in text.split(",")],
        default=[1, 2],
        help="back-end confirm_keyframes values to run, comma-separated (default 1,2)",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    for name in ("vslam", "bench"):
        logging.getLogger(name).setLevel(logging.WARNING if name == "vslam" else logging.INFO)
    if not args.data.is_dir():
        raise SystemExit(f"{args.data} is missing")
    if args.sfm_step < 1:
        raise SystemExit("--sfm-step must be >= 1")
    seq = open_sequence(args.data, max_frames=args.frames)
    assert isinstance(seq, KittiRawSequence)
    print(f"# kitti_raw_0001: {len(seq)} frames, {os.cpu_count()} cores", flush=True)

    t0 = time.perf_counter()
    sfm_dir, summary = cached_sfm(seq, args.sfm_step, args.cache)
    report("sfm_images", summary["total_images"])
    report("sfm_registered_images", summary["registered_images"])
    report("sfm_seconds_this_run", time.perf_counter() - t0, "s")
    report("sfm_seconds_when_run", float(summary["timings_s"]["total"]), "s")
    for confirm in args.confirm_keyframes:
        # [confirm=1]: the preset, every landmark enters at its first sighting; [confirm=2]:
        # landmarks wait for a second keyframe (BackendConfig.confirm_keyframes).
        tag = f"[confirm={confirm}]" if len(args.confirm_keyframes) > 1 else ""
        config = PipelineConfig.preset("kitti")
        config = config.with_(backend=config.backend.with_(confirm_keyframes=confirm))
        pipeline = Pipeline(seq.camera, config)
        t0 = time.perf_counter()
        result = pipeline.run(seq)
        wall = time.perf_counter() - t0
        report(f"frames{tag}", len(seq))
        report(f"posed_frames{tag}", len(result.world_from_cam))
        report(f"keyframes{tag}", len(result.keyframe_indices))
        report(f"lost_frames{tag}", len(result.lost_frames))
        report(f"fps{tag}", len(result.statuses) / wall)
        names = [seq.left_paths[i].name for i in result.frame_indices]
        a = sfm_agreement(result.world_from_cam, names, sfm_dir)
        report(f"compared_frames{tag}", a.registered)
        report(f"path_length{tag}", a.path_length_m, "m")
        report(f"agreement_rms{tag}", a.rms_m, "m")
        report(f"agreement_rms_pct_path{tag}", a.rms_pct, "%")
        report(f"agreement_max{tag}", a.max_m, "m")
        report(f"agreement_max_pct_path{tag}", a.max_pct, "%")
        report(f"sim3_scale{tag}", a.scale, "m per SfM unit")


if __name__ == "__main__":
    main()
