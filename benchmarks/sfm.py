"""SfM against ground-truth cameras: every Strecha scene and lund_door, vslam and plain pycolmap.

    .venv/bin/python benchmarks/sfm.py [--scenes fountain-P11 castle-P30 lund_door]
        [--mappers incremental global] [--skip-plain] [--growth] [--json out.json]

For each scene (../shared/data/strecha/* with gt_cameras, lund_door with its COLMAP reference):

- **plain pycolmap**, run directly in the same process: SIFT at 1,600 px with 8,192 features,
  exhaustive matching, one shared SIMPLE_RADIAL camera, incremental mapping; then global
  mapping (GLOMAP) on the same matches (its map time only);
- **vslam sfm** (`vslam.sfm.run_sfm`) with each mapper, with the intrinsics estimated (the
  principal point kept at the image centre), estimated with the principal point refined and,
  where the ground truth has them (Strecha), known and kept fixed. The defaults are the global
  mapper with the principal point refined (marked "defaults"); the incremental mapper with
  the principal point kept is the behaviour before them.

Each row prints registered / total images, wall time per stage, the total as a ratio to plain
pycolmap's, and the camera errors after a Sim(3) of the centres onto the ground truth: mean and
max centre error (ground-truth units: metres for Strecha) and in % of the camera extent (the
diagonal of the ground-truth centres' bounding box), and the mean / max rotation error.

`--growth` times the matching stage alone on 11, 30, 53 and every available image (the Strecha
scenes, lund_door and the left images of the KITTI clips): exhaustive against hybrid pairs.
Exhaustive matching above `--exhaustive-max-images` is extrapolated from its measured time per
pair (marked "est.").
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from vslam.eval.sfm_gt import (
    GroundTruthCameras,
    camera_accuracy,
    model_accuracy,
    read_colmap_cameras,
    read_strecha_cameras,
)
from vslam.export.colmap_adapter import from_reconstruction
from vslam.sfm import run_sfm
from vslam.sfm.matching import match_features

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PLAIN_SIZE, PLAIN_FEATURES = 1600, 8192

log = logging.getLogger("benchmarks.sfm")


def scenes(names: list[str] | None) -> dict[str, tuple[Path, GroundTruthCameras]]:
    """Scene name -> (image folder, ground truth) for every scene found (or the ones named)."""
    found: dict[str, tuple[Path, GroundTruthCameras]] = {}
    for folder in sorted((DATA / "strecha").glob("*/gt_cameras")):
        found[folder.parent.name] = (folder.parent / "images", read_strecha_cameras(folder))
    lund = DATA / "lund_door"
    if (lund / "colmap_ground_truth").is_dir():
        found["lund_door"] = (lund / "images", read_colmap_cameras(lund / "colmap_ground_truth"))
    if names:
        missing = sorted(set(names) - set(found))
        if missing:
            raise SystemExit(f"scenes not found under {DATA}: {', '.join(missing)}")
        found = {n: found[n] for n in names}
    if not found:
        raise SystemExit(f"no scenes under {DATA}")
    return found


def known_params(gt: GroundTruthCameras) -> tuple[float, float, float, float] | None:
    """(fx, fy, cx, cy) when the ground truth has one K for every image, else None."""
    if gt.K is None or not np.allclose(gt.K, gt.K[0], rtol=1e-6, atol=1e-6):
        return None
    K = gt.K[0]
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def plain_pycolmap(images: Path, work: Path, gt: GroundTruthCameras) -> list[dict[str, Any]]:
    """pycolmap used plainly (COLMAP's defaults): incremental, then global on the same matches."""
    db = work / "plain.db"
    times: dict[str, float] = {}
    pycolmap.set_random_seed(0)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = PLAIN_SIZE
    extraction.sift.max_num_features = PLAIN_FEATURES
    t0 = time.perf_counter()
    pycolmap.extract_features(
        str(db),
        str(images),
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
    )
    times["extract"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pycolmap.match_exhaustive(str(db))
    times["match"] = time.perf_counter() - t0
    rows = []
    for mapper in ("incremental", "global"):
        out = work / f"plain-{mapper}"
        out.mkdir()
        t0 = time.perf_counter()
        if mapper == "incremental":
            opts = pycolmap.IncrementalPipelineOptions()
            opts.random_seed = 0
            recs = pycolmap.incremental_mapping(str(db), str(images), str(out), options=opts)
        else:
            gopts = pycolmap.GlobalPipelineOptions()
            gopts.random_seed = 0
            recs = pycolmap.global_mapping(str(db), str(images), str(out), options=gopts)
        t_map = time.perf_counter() - t0
        stage = {**times, "map": t_map} if mapper == "incremental" else {"map": t_map}
        row: dict[str, Any] = {"config": f"plain pycolmap, {mapper}", "times": stage}
        if recs:
            best = max(recs.values(), key=lambda r: r.num_reg_images())
            model = from_reconstruction(best)
            row["registered"] = int(best.num_reg_images())
            row["accuracy"] = camera_accuracy(
                model.image_names, model.world_from_cam, gt, model.points
            ).as_dict()
        else:
            row["registered"] = 0
        rows.append(row)
    rows[0]["times"]["total"] = sum(rows[0]["times"].values())
    return rows


#: vslam rows per mapper: intrinsics estimated with the principal point kept at the centre (the
#: old defaults with the incremental mapper), estimated with it refined (the defaults with the
#: global mapper), and known (the ground truth's K, kept fixed; Strecha only).
VARIANTS: tuple[str, ...] = ("estimated", "estimated + principal point", "known, fixed")


def vslam_sfm(
    images: Path, work: Path, gt: GroundTruthCameras, mapper: str, variant: str
) -> dict[str, Any]:
    """`run_sfm` with its defaults, this mapper and this intrinsics variant."""
    out = work / f"vslam-{mapper}-{VARIANTS.index(variant)}"
    kwargs: dict[str, Any] = {"mapper": mapper, "refine_principal_point": False}
    if variant == "estimated + principal point":
        kwargs["refine_principal_point"] = True
    elif variant == "known, fixed":
        kwargs.update(camera_params=known_params(gt), intrinsics="fixed")
    summary = run_sfm(images, out, **kwargs)
    defaults = mapper == "global" and variant == "estimated + principal point"
    row: dict[str, Any] = {
        "config": f"vslam, {mapper}, intrinsics {variant}" + (" (defaults)" if defaults else ""),
        "times": dict(summary["timings_s"]),
        "registered": summary["registered_images"],
        "pairs": (summary.get("matching_stats") or {}).get("pairs_matched"),
        "camera": summary["cameras"][0]["params"] if summary.get("cameras") else None,
    }
    if summary["registered_images"] >= 3:
        row["accuracy"] = model_accuracy(out / "sparse" / "0", gt).as_dict()
    return row


def print_row(
    row: dict[str, Any], total_images: int, plain_total: float | None, metric: bool
) -> None:
    t = row["times"]
    stages = " ".join(f"{k} {t[k]:.1f}" for k in ("extract", "match", "map") if k in t)
    total = t.get("total")
    ratio = f" = {total / plain_total:.2f}x plain" if total and plain_total else ""
    line = f"  {row['config']:<58} {row['registered']}/{total_images}  {stages}"
    line += f"  total {total:.1f} s{ratio}" if total else ""
    if row.get("pairs") is not None:
        line += f"  ({row['pairs']} pairs)"
    print(line)
    a = row.get("accuracy")
    if a:
        unit, k = ("mm", 1000.0) if metric else ("x 1e-3 units", 1000.0)
        print(
            f"  {'':<58} centres mean {k * a['mean_centre_error']:.1f} {unit} "
            f"({a['mean_centre_error_pct']:.3f} %), max {k * a['max_centre_error']:.1f} {unit} "
            f"({a['max_centre_error_pct']:.3f} %); rotation mean "
            f"{a['mean_rotation_error_deg']:.3f} deg, max {a['max_rotation_error_deg']:.3f} deg"
        )


def growth(sets: dict[str, list[Path]], exhaustive_max: int) -> list[dict[str, Any]]:
    """Matching time of exhaustive and hybrid pairs on growing image sets."""
    rows = []
    for label, folders in sets.items():
        with tempfile.TemporaryDirectory(prefix="sfm-growth-") as tmp:
            root = Path(tmp) / "images"
            root.mkdir()
            for folder in folders:
                (root / f"{folder.parent.name}-{folder.name}").symlink_to(folder.resolve())
            names = [
                str(p.relative_to(root)) for p in sorted(root.glob("*/*")) if p.suffix != ".txt"
            ]
            db = Path(tmp) / "features.db"
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.max_image_size = 1600
            extraction.sift.first_octave = 0
            t0 = time.perf_counter()
            pycolmap.extract_features(
                str(db),
                str(root),
                image_names=names,
                camera_mode=pycolmap.CameraMode.AUTO,
                extraction_options=extraction,
            )
            t_extract = time.perf_counter() - t0
            row: dict[str, Any] = {"set": label, "images": len(names), "extract_s": t_extract}
            token = pycolmap.CancellationToken()
            for mode in ("hybrid", "exhaustive"):
                copy = Path(tmp) / f"{mode}.db"
                shutil.copy(db, copy)
                pairs_all = len(names) * (len(names) - 1) // 2
                if mode == "exhaustive" and len(names) > exhaustive_max:
                    per_pair = rows[-1]["exhaustive_s"] / rows[-1]["exhaustive_pairs"]
                    row.update(exhaustive_s=per_pair * pairs_all, exhaustive_pairs=pairs_all)
                    row["exhaustive_estimated"] = True
                    continue
                stats = match_features(copy, mode, overlap=10, num_threads=-1, token=token)
                row[f"{mode}_s"] = stats["time_s"]
                row[f"{mode}_pairs"] = stats["pairs_matched"]
        est = " est." if row.get("exhaustive_estimated") else ""
        print(
            f"  {label:<34} {row['images']:>4} images: hybrid {row['hybrid_s']:7.1f} s "
            f"({row['hybrid_pairs']} pairs), exhaustive {row['exhaustive_s']:7.1f} s{est} "
            f"({row['exhaustive_pairs']} pairs): {row['exhaustive_s'] / row['hybrid_s']:.1f}x"
        )
        rows.append(row)
    return rows


def growth_sets() -> dict[str, list[Path]]:
    strecha = [DATA / "strecha" / n / "images" for n in ("fountain-P11", "castle-P30")]
    lund = [DATA / "lund_door" / "images"]
    kitti = [DATA / "kitti_seqA" / "image_l", DATA / "kitti_raw_0001" / "image_00" / "data"]
    sets = {
        "fountain-P11": strecha[:1],
        "castle-P30": strecha[1:],
        "Strecha + lund_door": strecha + lund,
        "all (+ KITTI left images)": strecha + lund + kitti,
    }
    return {k: v for k, v in sets.items() if all(f.is_dir() for f in v)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", help="scene names (default: all found)")
    parser.add_argument("--mappers", nargs="+", default=["incremental", "global"])
    parser.add_argument("--skip-plain", action="store_true", help="no plain pycolmap rows")
    parser.add_argument("--skip-scenes", action="store_true", help="only --growth")
    parser.add_argument("--growth", action="store_true", help="matching time on growing sets")
    parser.add_argument("--exhaustive-max-images", type=int, default=60)
    parser.add_argument("--json", type=Path, help="write every figure to this file")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    pycolmap.logging.minloglevel = 2
    report: dict[str, Any] = {"cores": os.cpu_count(), "scenes": {}}
    print(f"SfM against ground truth, {os.cpu_count()} cores")
    for name, (images, gt) in ({} if args.skip_scenes else scenes(args.scenes)).items():
        total = len(gt.names)
        print(f"\n{name}: {total} images, camera extent {gt.camera_extent:.2f}")
        rows: list[dict[str, Any]] = []
        with tempfile.TemporaryDirectory(prefix=f"sfm-{name}-") as tmp:
            plain_total = None
            if not args.skip_plain:
                plain = plain_pycolmap(images, Path(tmp), gt)
                plain_total = plain[0]["times"]["total"]
                rows += plain
                for row in plain:
                    print_row(row, total, plain_total, gt.metric)
            variants = VARIANTS if known_params(gt) else VARIANTS[:2]
            for mapper in args.mappers:
                for variant in variants:
                    row = vslam_sfm(images, Path(tmp), gt, mapper, variant)
                    rows.append(row)
                    print_row(row, total, plain_total, gt.metric)
        report["scenes"][name] = rows
    if args.growth:
        print("\nmatching time as the set grows (first_octave 0 features, 1,600 px):")
        report["growth"] = growth(growth_sets(), args.exhaustive_max_images)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
