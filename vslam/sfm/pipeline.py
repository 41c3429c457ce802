"""Structure from motion for unordered or ordered monocular image sets, with pycolmap.

`run_sfm` runs pycolmap's SIFT feature extraction, matching (sequential or exhaustive) and
incremental mapping, then writes the same kind of outputs as `vslam run`:

    out_dir/trajectory_tum.txt     registered images in name order; timestamp = image index
    out_dir/trajectory_kitti.txt   the same poses, KITTI format
    out_dir/map.ply                3D points with the colours pycolmap extracted
    out_dir/sparse/0/*.bin|txt     the COLMAP model (cameras, images, points3D, frames, rigs)
    out_dir/summary.json           registered_images, total_images, complete, ...

Poses and points are in COLMAP's gauge: arbitrary origin, orientation and scale (monocular).
When some images do not register (pure forward motion, too little overlap, unreadable files),
the summary says `complete: false`, lists them in `unregistered_images` and explains in
`message`; only the largest model is written. This module calls pycolmap's pipeline entry points;
every conversion of its types goes through `vslam.export.colmap_adapter`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pycolmap

from vslam.export.colmap_adapter import (
    MODEL_FILES,
    from_reconstruction,
    reconstruction_stats,
    write_model,
)
from vslam.io import write_kitti, write_ply, write_tum
from vslam.io.atomic import atomic_write
from vslam.io.base import find_images
from vslam.sfm.matching import MATCHING_MODES, Matching, match_features

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, float], None]
StopCallback = Callable[[], bool]

#: Camera models pycolmap can estimate (COLMAP names).
CAMERA_MODELS: tuple[str, ...] = tuple(
    name for name in pycolmap.CameraModelId.__members__ if name != "INVALID"
)
#: How images map to cameras: "auto" shares one camera between consecutive images of equal size
#: and EXIF focal length, "single" forces one camera (images of another size are skipped),
#: "per_image" gives every image its own intrinsics.
CAMERA_MODES: dict[str, pycolmap.CameraMode] = {
    "auto": pycolmap.CameraMode.AUTO,
    "single": pycolmap.CameraMode.SINGLE,
    "per_image": pycolmap.CameraMode.PER_IMAGE,
}
#: Files `run_sfm` writes directly in out_dir (the model goes to out_dir/sparse/0).
SFM_OUTPUT_FILES: tuple[str, ...] = (
    "trajectory_tum.txt",
    "trajectory_kitti.txt",
    "map.ply",
    "summary.json",
)
#: Overall progress fraction at the start of each stage.
STAGES: dict[str, tuple[float, float]] = {
    "extract": (0.0, 0.55),
    "match": (0.55, 0.70),
    "map": (0.70, 0.97),
    "write": (0.97, 1.0),
}


class SfmError(ValueError):
    """Bad input to `run_sfm` (missing folder, too few images, unknown option)."""


def list_images(images_dir: str | Path) -> list[str]:
    """Image files under `images_dir` (recursively, hidden folders skipped), as POSIX paths
    relative to it, in natural order ("img2" before "img10").

    Raises:
        SfmError: the folder is missing.
    """
    root = Path(images_dir)
    if not root.is_dir():
        raise SfmError(f"{root}: image folder is missing")
    return find_images(root)


class _Progress:
    """Maps per-stage fractions to an overall fraction and calls the user's callback safely."""

    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback
        self.last = 0.0

    def __call__(self, stage: str, fraction: float = 0.0) -> None:
        lo, hi = STAGES.get(stage, (1.0, 1.0))
        value = max(self.last, min(1.0, lo + (hi - lo) * min(max(fraction, 0.0), 1.0)))
        self.last = value
        if self.callback is None:
            return
        try:
            self.callback(stage, value)
        except Exception:  # a broken progress sink must not break the reconstruction
            log.exception("progress callback failed")


class _StopWatcher:
    """Polls `should_stop` in a thread and cancels pycolmap's CancellationToken when it is True.

    pycolmap releases the GIL during feature extraction and mapping (which the token can cancel);
    exhaustive/sequential matching holds it, so a stop request is seen after matching ends.
    """

    def __init__(self, should_stop: StopCallback | None, period_s: float = 0.1) -> None:
        self.should_stop = should_stop
        self.token = pycolmap.CancellationToken()
        self.period_s = period_s
        self.stopped = False
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> bool:
        if not self.stopped and self.should_stop is not None:
            try:
                if self.should_stop():
                    self.stopped = True
                    self.token.cancel()
            except Exception:
                log.exception("should_stop callback failed")
        return self.stopped

    def _run(self) -> None:
        while not self._done.wait(self.period_s):
            if self.poll():
                return

    def __enter__(self) -> _StopWatcher:
        if self.should_stop is not None:
            self._thread = threading.Thread(target=self._run, name="sfm-stop", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


@contextlib.contextmanager
def _colmap_log_level(level: int) -> Iterator[None]:
    """Temporarily set glog's minimum level for pycolmap (0 info, 1 warning, 2 error)."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def _remove_stale(out: Path) -> None:
    for name in SFM_OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    model_dir = out / "sparse" / "0"
    for names in MODEL_FILES.values():
        for name in names:
            (model_dir / name).unlink(missing_ok=True)


def run_sfm(
    images_dir: str | Path,
    out_dir: str | Path,
    *,
    matching: Matching = "hybrid",
    camera_model: str = "SIMPLE_RADIAL",
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    camera_mode: Literal["auto", "single", "per_image"] = "auto",
    max_image_size: int = 1600,
    max_num_features: int = 8192,
    first_octave: int = 0,
    sequential_overlap: int = 10,
    retrieval_images: int = 5,
    init_max_forward_motion: float = 0.95,
    init_min_tri_angle_deg: float = 16.0,
    num_threads: int = -1,
    seed: int = 0,
    model_format: Literal["binary", "text", "both"] = "binary",
    keep_database: bool = False,
) -> dict[str, Any]:
    """Reconstruct cameras and points from the images in `images_dir`; write outputs to `out_dir`.

    Args:
        images_dir: folder of images (searched recursively; JPEG, PNG, ...).
        out_dir: output folder (created). Earlier outputs of `run_sfm` there are removed first.
        matching: which pairs are matched (see `vslam.sfm.matching`): "hybrid" (each image
            against the next `sequential_overlap` ones plus its `retrieval_images` most similar
            by vocabulary-tree retrieval), "sequential" (the overlap only), "retrieval" or
            "exhaustive" (every pair).
        camera_model: COLMAP camera model to estimate (see `CAMERA_MODELS`).
        progress: called as `progress(stage, overall_fraction)` with stage one of "extract",
            "match", "map", "write", "done"; fractions grow monotonically to 1.0. During
            mapping it is driven by pycolmap's image-registration callbacks.
        should_stop: polled (every 0.1 s and between stages); True cancels the run, which then
            writes only summary.json with `status: "cancelled"`.
        camera_mode: "auto" (one camera per run of images with equal size and EXIF focal
            length: one camera for a set from one device), "single" (one camera for all;
            images of a different size are skipped) or "per_image".
        max_image_size: images are downscaled so their longer side is at most this (px) for
            feature extraction (keypoints are reported at full resolution).
        max_num_features: SIFT features per image.
        first_octave: SIFT's first pyramid octave: 0 starts at the (downscaled) image, -1 at
            twice its size (COLMAP's default: finer, smaller features, at about 4x the time of
            extraction and more matches to verify and map).
        sequential_overlap: "hybrid", "sequential": images ahead each image is matched with.
        retrieval_images: "hybrid", "retrieval": most similar images each image is matched with.
        init_max_forward_motion, init_min_tri_angle_deg: the incremental mapper's tests of its
            first image pair (COLMAP's defaults): the largest forward component of their unit
            baseline, and the smallest median triangulation angle (degrees; halved twice when
            no pair passes). A car driving straight needs 1.0 and a few degrees: every pair of
            its images moves forward.
        num_threads: threads for pycolmap (-1: all cores).
        seed: random seed for pycolmap's RANSAC and mapping (repeatable runs).
        model_format: COLMAP model files to write: "binary", "text" or "both".
        keep_database: keep pycolmap's feature database as out_dir/database.db.
    Returns:
        the summary (also written to out_dir/summary.json): `status` ("complete", "incomplete",
        "failed", "cancelled"), `complete` (every image registered), `registered_images`,
        `total_images`, `unregistered_images`, `mean_reprojection_error_px`, counts, camera,
        timings (s) and the files written.
    Raises:
        SfmError: missing folder, fewer than 2 images, unknown matching or camera model, an
            initial-pair test out of range.
    """
    t_start = time.perf_counter()
    if matching not in MATCHING_MODES:
        raise SfmError(f"matching must be one of {', '.join(MATCHING_MODES)}, got {matching!r}")
    if camera_model not in CAMERA_MODELS:
        raise SfmError(f"unknown camera model {camera_model!r}; choose one of {CAMERA_MODELS}")
    if camera_mode not in CAMERA_MODES:
        raise SfmError(f"camera_mode must be one of {list(CAMERA_MODES)}, got {camera_mode!r}")
    if first_octave not in (-1, 0, 1):
        raise SfmError(f"first_octave must be -1, 0 or 1, got {first_octave!r}")
    if model_format not in ("binary", "text", "both"):
        raise SfmError(f"model_format must be binary, text or both, got {model_format!r}")
    if not 0.0 < init_max_forward_motion <= 1.0 or not 0.0 < init_min_tri_angle_deg < 90.0:
        raise SfmError(
            "init_max_forward_motion must be in (0, 1] and init_min_tri_angle_deg in (0, 90), "
            f"got {init_max_forward_motion!r} and {init_min_tri_angle_deg!r}"
        )
    root = Path(images_dir)
    names = list_images(root)
    if len(names) < 2:
        raise SfmError(f"{root}: SfM needs at least 2 images, found {len(names)}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SfmError(f"{out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    _remove_stale(out)
    report = _Progress(progress)
    options = {
        "camera_mode": camera_mode,
        "max_image_size": max_image_size,
        "max_num_features": max_num_features,
        "first_octave": first_octave,
        "sequential_overlap": sequential_overlap,
        "retrieval_images": retrieval_images,
        "init_max_forward_motion": init_max_forward_motion,
        "init_min_tri_angle_deg": init_min_tri_angle_deg,
        "num_threads": num_threads,
        "seed": seed,
    }
    summary: dict[str, Any] = {
        "mode": "sfm",
        "images_dir": str(root),
        "matching": matching,
        "camera_model": camera_model,
        "options": options,
        "total_images": len(names),
        "images": names,
    }
    timings: dict[str, float] = {}
    # pycolmap's glog: info with vslam at DEBUG, warnings at INFO, else errors only
    level = 0 if log.isEnabledFor(logging.DEBUG) else 1 if log.isEnabledFor(logging.INFO) else 2
    work = Path(tempfile.mkdtemp(prefix=".sfm-work-", dir=out))
    try:
        with _colmap_log_level(level), _StopWatcher(should_stop) as stop:
            pycolmap.set_random_seed(seed)
            db = work / "database.db"
            recs = None
            try:
                t0 = time.perf_counter()
                _extract(root, db, names, camera_model, camera_mode, options, report, stop)
                timings["extract"] = time.perf_counter() - t0
                if not stop.poll():
                    t0 = time.perf_counter()
                    report("match", 0.0)
                    summary["matching_stats"] = match_features(
                        db,
                        matching,
                        overlap=int(options["sequential_overlap"]),
                        num_threads=int(options["num_threads"]),
                        token=stop.token,
                        retrieval_images=int(options["retrieval_images"]),
                        seed=seed,
                    )
                    report("match", 1.0)
                    timings["match"] = time.perf_counter() - t0
                if not stop.poll():
                    t0 = time.perf_counter()
                    recs = _map(root, db, work / "sparse", len(names), options, report, stop)
                    timings["map"] = time.perf_counter() - t0
            except InterruptedError:
                stop.stopped = True
            features = _features_per_image(db)
            if keep_database and db.is_file():
                shutil.move(str(db), out / "database.db")
            if stop.stopped or stop.poll():
                summary.update(_cancelled_summary(names, timings))
            else:
                report("write", 0.0)
                t0 = time.perf_counter()
                unread = {
                    n: _unread_reason(root / n, camera_mode) for n in names if n not in features
                }
                summary.update(
                    _write_results(recs or {}, names, features, unread, out, model_format)
                )
                timings["write"] = time.perf_counter() - t0
    finally:
        shutil.rmtree(work, ignore_errors=True)
    timings["total"] = time.perf_counter() - t_start
    summary["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    _write_json(out / "summary.json", summary)
    report("done", 1.0)
    log.info(
        "SfM %s: %s, %d/%d images registered in %.1f s",
        root,
        summary["status"],
        summary["registered_images"],
        len(names),
        timings["total"],
    )
    return summary


# ---------------------------------------------------------------------------- stages
def _extract(
    root: Path,
    db: Path,
    names: list[str],
    camera_model: str,
    camera_mode: str,
    options: dict[str, Any],
    report: _Progress,
    stop: _StopWatcher,
) -> None:
    """Import the images (cameras as `camera_mode` says) then extract SIFT in
    batches of one image per thread, so progress advances per batch.

    Images pycolmap cannot import (unreadable, or a size differing from the shared camera's)
    are left out of the database; `_unread_reason` explains them in the summary.
    """
    report("extract", 0.0)
    pycolmap.Database.open(str(db)).close()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    mode = CAMERA_MODES[camera_mode]
    pycolmap.import_images(str(db), str(root), camera_mode=mode, image_names=names, options=reader)
    with pycolmap.Database.open(str(db)) as database:
        imported = {str(im.name) for im in database.read_all_images()}
    todo = [n for n in names if n in imported]
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(options["max_image_size"])
    extraction.num_threads = int(options["num_threads"])
    extraction.sift.max_num_features = int(options["max_num_features"])
    extraction.sift.first_octave = int(options["first_octave"])
    threads = options["num_threads"] if options["num_threads"] > 0 else (os.cpu_count() or 1)
    batch = max(1, int(threads))
    for start in range(0, len(todo), batch):
        if stop.poll():
            return
        pycolmap.extract_features(
            str(db),
            str(root),
            image_names=todo[start : start + batch],
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
            cancellation_token=stop.token,
        )
        report("extract", min(len(todo), start + batch) / max(len(todo), 1))


def _unread_reason(path: Path, camera_mode: str) -> str:
    """Why pycolmap did not import an image file."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return "not read (unreadable or unsupported image file)"
    if camera_mode == "single":
        return (
            f"not used: its size {img.shape[1]}x{img.shape[0]} differs from the single "
            "camera's (camera_mode 'single'; use 'auto' for mixed sizes)"
        )
    return "not imported by pycolmap"


def _map(
    root: Path,
    db: Path,
    work: Path,
    total: int,
    options: dict[str, Any],
    report: _Progress,
    stop: _StopWatcher,
) -> dict[int, pycolmap.Reconstruction]:
    """Incremental mapping; progress counts registrations reported by pycolmap's callbacks."""
    report("map", 0.0)
    work.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(options["num_threads"])
    opts.random_seed = int(options["seed"])
    opts.mapper.random_seed = int(options["seed"])
    opts.triangulation.random_seed = int(options["seed"])
    opts.mapper.init_max_forward_motion = float(options["init_max_forward_motion"])
    opts.mapper.init_min_tri_angle = float(options["init_min_tri_angle_deg"])
    registered = [0]

    def on_initial_pair() -> None:
        registered[0] += 2
        log.debug("initial pair registered")
        report("map", registered[0] / total)
        stop.poll()

    def on_next_image() -> None:
        registered[0] += 1
        report("map", registered[0] / total)
        stop.poll()

    return pycolmap.incremental_mapping(
        str(db),
        str(root),
        str(work),
        options=opts,
        initial_image_pair_callback=on_initial_pair,
        next_image_callback=on_next_image,
        cancellation_token=stop.token,
    )


def _features_per_image(db: Path) -> dict[str, int]:
    """Keypoints per image name in the database (images that failed to load are absent)."""
    if not db.is_file():
        return {}
    with pycolmap.Database.open(str(db)) as database:
        return {
            str(im.name): int(database.num_keypoints_for_image(im.image_id))
            for im in database.read_all_images()
        }


# ---------------------------------------------------------------------------- outputs
def _cancelled_summary(names: list[str], timings: dict[str, float]) -> dict[str, Any]:
    done = ", ".join(timings) or "nothing"
    return {
        "status": "cancelled",
        "complete": False,
        "cancelled": True,
        "registered_images": 0,
        "unregistered_images": list(names),
        "message": f"cancelled (finished stages: {done}); no model written",
        "files": [],
    }


def _write_results(
    recs: dict[int, pycolmap.Reconstruction],
    names: list[str],
    features: dict[str, int],
    unread: dict[str, str],
    out: Path,
    model_format: str,
) -> dict[str, Any]:
    sizes = sorted((int(r.num_reg_images()) for r in recs.values()), reverse=True)
    base: dict[str, Any] = {"cancelled": False, "num_models": len(recs), "model_sizes": sizes}
    reasons: dict[str, str] = dict(unread)
    for name in names:
        if name in features and features[name] == 0:
            reasons[name] = "no features extracted"
    if not recs or sizes[0] == 0:
        for name in names:
            reasons.setdefault(name, "not registered (no reconstruction could be initialised)")
        return {
            **base,
            "status": "failed",
            "complete": False,
            "registered_images": 0,
            "unregistered_images": list(names),
            "unregistered_reasons": reasons,
            "message": (
                f"pycolmap could not reconstruct any of the {len(names)} images (no image pair "
                "with enough matches and parallax: identical views, pure forward motion or too "
                "little overlap); no model written"
            ),
            "mean_reprojection_error_px": None,
            "files": [],
        }
    best = max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    model = from_reconstruction(best)
    registered = set(model.image_names)
    others = {  # image name -> index of the smaller model that registered it
        str(r.image(j).name): i for i, r in recs.items() if r is not best for j in r.reg_image_ids()
    }
    for name in names:
        if name in registered:
            continue
        if name in others:
            reasons.setdefault(
                name, f"registered only in a separate smaller model ({others[name]})"
            )
        else:
            reasons.setdefault(name, "not registered (too few verified matches to the model)")
    unregistered = [n for n in names if n not in registered]
    index_of = {n: i for i, n in enumerate(names)}
    order = sorted(range(len(model.image_names)), key=lambda i: index_of[model.image_names[i]])
    poses = model.world_from_cam[order]
    stamps = np.array([float(index_of[model.image_names[i]]) for i in order])
    files: list[Path] = []
    atomic_write(out / "trajectory_tum.txt", lambda p: write_tum(p, poses, stamps))
    atomic_write(out / "trajectory_kitti.txt", lambda p: write_kitti(p, poses))
    files += [out / "trajectory_tum.txt", out / "trajectory_kitti.txt"]
    finite = np.isfinite(model.points).all(axis=1)
    atomic_write(
        out / "map.ply", lambda p: write_ply(p, model.points[finite], model.colors[finite])
    )
    files.append(out / "map.ply")
    for fmt in ("binary", "text") if model_format == "both" else (model_format,):
        files += write_model(best, out / "sparse" / "0", fmt)  # type: ignore[arg-type]
    stats = reconstruction_stats(best)
    complete = not unregistered
    if complete:
        message = f"all {len(names)} images registered"
    else:
        message = (
            f"INCOMPLETE: only {len(registered)} of {len(names)} images registered; the model "
            f"covers part of the set ({len(unregistered)} unregistered: "
            f"{', '.join(unregistered[:5])}{', ...' if len(unregistered) > 5 else ''})"
        )
        if len(recs) > 1:
            message += f"; pycolmap built {len(recs)} separate models, the largest is written"
    cameras = [
        {
            "camera_id": c.camera_id,
            "model": c.model,
            "width": c.width,
            "height": c.height,
            "params": [float(v) for v in c.params],
        }
        for c in model.cameras
    ]
    return {
        **base,
        "status": "complete" if complete else "incomplete",
        "complete": complete,
        "registered_images": len(registered),
        "unregistered_images": unregistered,
        "unregistered_reasons": {n: reasons[n] for n in unregistered},
        "message": message,
        "points3D": stats["points3D"],
        "observations": stats["observations"],
        "mean_track_length": _finite_or_none(stats["mean_track_length"]),
        "mean_reprojection_error_px": _finite_or_none(stats["mean_reprojection_error_px"]),
        "cameras": cameras,
        "scale": "arbitrary (monocular SfM; COLMAP's gauge)",
        "trajectory_rows": "registered images in name order; TUM timestamp = image index",
        "files": [str(f) for f in files],
    }


def _write_json(path: Path, data: dict[str, Any]) -> None:
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    atomic_write(path, lambda p: p.write_text(text))
