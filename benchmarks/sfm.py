"""SfM on lund_door (12 photos, COLMAP reference): time per stage, registration, accuracy.

    .venv/bin/python benchmarks/sfm.py [--matching sequential exhaustive] [--max-image-size 1600]

Prints, for each matching mode: wall time per stage, registered images, mean reprojection error
and camera-centre error after a Sim(3) alignment to the reference (absolute and in % of the
scene extent: the 1-99 percentile bounding-box diagonal of the reference points).
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from vslam.eval import umeyama
from vslam.export.colmap_adapter import read_model
from vslam.sfm import run_sfm

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "lund_door"


def centre_errors(est_dir: Path, ref_dir: Path) -> tuple[np.ndarray, float, float]:
    """(per-image centre errors after Sim(3), scene extent, camera extent), reference units."""
    ref = read_model(ref_dir)
    est = read_model(est_dir)
    names = [n for n in est.image_names if n in ref.image_names]
    ref_c = np.array([ref.camera_centers[ref.image_names.index(n)] for n in names])
    est_c = np.array([est.camera_centers[est.image_names.index(n)] for n in names])
    R, t, s = umeyama(est_c, ref_c, with_scale=True)
    errors = np.linalg.norm(s * est_c @ R.T + t - ref_c, axis=1)
    lo, hi = np.percentile(ref.points, [1, 99], axis=0)
    return errors, float(np.linalg.norm(hi - lo)), float(np.linalg.norm(np.ptp(ref_c, axis=0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matching", nargs="+", default=["sequential", "exhaustive"])
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--max-features", type=int, default=8192)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if not (DATA / "images").is_dir():
        raise SystemExit(f"{DATA} is missing")
    print(
        f"lund_door: 12 images 1296x1936, {os.cpu_count()} cores, max image size "
        f"{args.max_image_size}, {args.max_features} SIFT features"
    )
    for matching in args.matching:
        with tempfile.TemporaryDirectory() as tmp:
            s = run_sfm(
                DATA / "images",
                Path(tmp),
                matching=matching,
                max_image_size=args.max_image_size,
                max_num_features=args.max_features,
            )
            t = s["timings_s"]
            print(
                f"\n[{matching}] {s['status']}: {s['registered_images']}/{s['total_images']} "
                f"registered, {s.get('points3D', 0)} points, {s.get('observations', 0)} "
                f"observations"
            )
            print(
                f"  time: extract {t.get('extract', 0):.1f} s, match {t.get('match', 0):.1f} s, "
                f"map {t.get('map', 0):.1f} s, total {t['total']:.1f} s"
            )
            if not s["registered_images"]:
                continue
            print(
                f"  mean reprojection error {s['mean_reprojection_error_px']:.3f} px, "
                f"mean track length {s['mean_track_length']:.2f}"
            )
            errors, extent, cam_extent = centre_errors(
                Path(tmp) / "sparse" / "0", DATA / "colmap_ground_truth"
            )
            print(
                f"  camera centres after Sim(3): max {errors.max():.4f}, mean "
                f"{errors.mean():.4f} (reference units) = {100 * errors.max() / extent:.4f} % "
                f"of the scene extent {extent:.2f} ({100 * errors.max() / cam_extent:.4f} % of "
                f"the camera extent {cam_extent:.2f})"
            )
            cam = s["cameras"][0]
            print(f"  camera {cam['model']} {cam['params']}")


if __name__ == "__main__":
    main()
