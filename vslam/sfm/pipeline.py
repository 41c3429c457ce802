"""Structure from motion for unordered or ordered monocular image sets, with pycolmap.

`run_sfm` imports the images with cameras (`vslam.sfm.cameras`: one shared camera for a set from
one camera by default, optionally with known intrinsics), runs pycolmap's SIFT feature
extraction, matching (`vslam.sfm.matching`) and mapping (`vslam.sfm.mapping`: incremental or
global), then writes the same kind of outputs as `vslam run` (`vslam.sfm.outputs`):

    out_dir/trajectory_tum.txt     registered images in name order; timestamp = image index
    out_dir/trajectory_kitti.txt   the same poses, KITTI format
    out_dir/map.ply                3D points with the colours pycolmap extracted
    out_dir/sparse/0/*.bin|txt     the COLMAP model (cameras, images, points3D, frames, rigs)
    out_dir/summary.json           registered_images, total_images, complete, camera, mapper ...

Poses and points are in COLMAP's gauge: arbitrary origin, orientation and scale (monocular).
When some images do not register (pure forward motion, too little overlap, unreadable files),
the summary says `complete: false`, lists them in `unregistered_images` and explains in
`message`; only the largest model is written.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import pycolmap

from vslam.io.base import find_images
from vslam.io.intrinsics import IntrinsicsError, check_camera_params
from vslam.sfm.cameras import (
    CAMERA_MODELS,
    CAMERA_MODES,
    INTRINSICS,
    CameraMode,
    CameraSetupError,
    Intrinsics,
    import_cameras,
    plan_cameras,
    unread_reason,
)
from vslam.sfm.mapping import MAPPERS, Mapper, MapperSettings, map_images
from vslam.sfm.matching import MATCHING_MODES, Matching, match_features
from vslam.sfm.outputs import cancelled_summary, remove_stale, write_json, write_results
from vslam.sfm.progress import Progress, ProgressCallback, StopCallback, StopWatcher

log = logging.getLogger(__name__)


class SfmError(ValueError):
    """Bad input to `run_sfm` (missing folder, too few images, unknown option, absurd
    intrinsics)."""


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


@contextlib.contextmanager
def _colmap_log_level(level: int) -> Iterator[None]:
    """Temporarily set glog's minimum level for pycolmap (0 info, 1 warning, 2 error)."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _check_options(
    matching: str,
    mapper: str,
    camera_model: str | None,
    camera_mode: str,
    camera_params: Sequence[float] | None,
    intrinsics: str | None,
    model_format: str,
    first_octave: int,
    init_max_forward_motion: float,
    init_min_tri_angle_deg: float,
) -> None:
    """Raise SfmError for an option out of range (before any work)."""
    if matching not in MATCHING_MODES:
        raise SfmError(f"matching must be one of {', '.join(MATCHING_MODES)}, got {matching!r}")
    if mapper not in MAPPERS:
        raise SfmError(f"mapper must be one of {list(MAPPERS)}, got {mapper!r}")
    if camera_model is not None and camera_model not in CAMERA_MODELS:
        raise SfmError(f"unknown camera model {camera_model!r}; choose one of {CAMERA_MODELS}")
    if camera_mode not in CAMERA_MODES:
        raise SfmError(f"camera_mode must be one of {list(CAMERA_MODES)}, got {camera_mode!r}")
    if intrinsics is not None and intrinsics not in INTRINSICS:
        raise SfmError(f"intrinsics must be one of {list(INTRINSICS)}, got {intrinsics!r}")
    if intrinsics is not None and camera_params is None:
        raise SfmError(
            f"intrinsics {intrinsics!r} applies to known camera params; none were given "
            "(without them the intrinsics are estimated)"
        )
    if camera_params is not None:
        if camera_mode == "per_image":
            raise SfmError(
                "camera params describe one camera shared by all images; camera_mode "
                "'per_image' gives every image its own: use 'auto' or 'single'"
            )
        try:
            check_camera_params(camera_params)
        except IntrinsicsError as exc:
            raise SfmError(str(exc)) from None
    if first_octave not in (-1, 0, 1):
        raise SfmError(f"first_octave must be -1, 0 or 1, got {first_octave!r}")
    if model_format not in ("binary", "text", "both"):
        raise SfmError(f"model_format must be binary, text or both, got {model_format!r}")
    if not 0.0 < init_max_forward_motion <= 1.0 or not 0.0 < init_min_tri_angle_deg < 90.0:
        raise SfmError(
            "init_max_forward_motion must be in (0, 1] and init_min_tri_angle_deg in (0, 90), "
            f"got {init_max_forward_motion!r} and {init_min_tri_angle_deg!r}"
        )


def run_sfm(
    images_dir: str | Path,
    out_dir: str | Path,
    *,
    matching: Matching = "hybrid",
    mapper: Mapper = "global",
    camera_model: str | None = None,
    camera_mode: CameraMode = "auto",
    camera_params: Sequence[float] | None = None,
    intrinsics: Intrinsics | None = None,
    refine_principal_point: bool | None = None,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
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
        mapper: "global" (default; GLOMAP: rotation averaging and global positioning; no
            progress until it returns, and a stop request during it is seen when it returns;
            when it fails or leaves images unregistered, the incremental mapper runs as well
            and the model registering more images is kept, see `vslam.sfm.mapping`) or
            "incremental" (pycolmap's incremental mapper alone: the behaviour before global
            became the default).
        camera_model: COLMAP camera model (see `CAMERA_MODELS`); default SIMPLE_RADIAL when the
            intrinsics are estimated, PINHOLE with `camera_params`.
        camera_mode: "auto" (one shared camera when all images come from one camera: same
            size, same EXIF make, model and focal length where present; else one per such
            group), "single" (one camera for all; images of another size are skipped) or
            "per_image".
        camera_params: known intrinsics (fx, fy, cx, cy) in pixels of the full-resolution
            images, for the shared camera.
        intrinsics: with `camera_params`: "fixed" (default: no bundle adjustment refines the
            focal length, principal point or distortion) or "refine" (focal length and
            distortion refined from the known start, principal point kept).
        refine_principal_point: bundle adjustment also refines the principal point (COLMAP
            keeps it at the image centre, or at the known value). Well constrained only when
            one camera is shared by many images with varied views; a principal point off the
            centre then no longer tilts every camera. Not with fixed intrinsics. None
            (default): on when the intrinsics are estimated and `camera_mode` is not
            "per_image", off otherwise (known intrinsics keep their principal point).
        progress: called as `progress(stage, overall_fraction)` with stage one of "extract",
            "match", "map", "write", "done"; fractions grow monotonically to 1.0. During
            incremental mapping it is driven by pycolmap's image-registration callbacks.
        should_stop: polled (every 0.1 s and between stages); True cancels the run, which then
            writes only summary.json with `status: "cancelled"`.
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
        `total_images`, `unregistered_images`, `mean_reprojection_error_px`, counts, `mapper`
        (the mapper whose model was written), `mapper_requested`, `mapper_fallback` (None, or
        why the incremental mapper ran after the global one and what each registered),
        `camera` (mode used, number of cameras, source, intrinsics, given and final params,
        `refine_principal_point`), `matching_stats` (mode, pairs matched and verified, time,
        vocabulary), timings (s) and the files written.
    Raises:
        SfmError: missing folder, fewer than 2 images, an unknown option, an initial-pair test
            out of range, absurd camera params (non-finite, focal <= 0, principal point outside
            the image) or camera params with images from several cameras or "per_image".
    """
    t_start = time.perf_counter()
    _check_options(
        matching,
        mapper,
        camera_model,
        camera_mode,
        camera_params,
        intrinsics,
        model_format,
        first_octave,
        init_max_forward_motion,
        init_min_tri_angle_deg,
    )
    known = None if camera_params is None else tuple(float(v) for v in camera_params)
    model_name = camera_model or ("SIMPLE_RADIAL" if known is None else "PINHOLE")
    fixed = known is not None and (intrinsics or "fixed") == "fixed"
    if refine_principal_point is None:
        refine_principal_point = known is None and camera_mode != "per_image"
    if fixed and refine_principal_point:
        raise SfmError(
            "refine_principal_point contradicts fixed known intrinsics; use intrinsics "
            "'refine' to refine them from the known start"
        )
    root = Path(images_dir)
    names = list_images(root)
    if len(names) < 2:
        raise SfmError(f"{root}: SfM needs at least 2 images, found {len(names)}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SfmError(f"{out} exists and is not a folder")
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
        "mapper": mapper,
        "mapper_requested": mapper,
        "mapper_fallback": None,
        "camera_model": model_name,
        "options": options,
        "total_images": len(names),
        "images": names,
    }
    timings: dict[str, float] = {}
    # pycolmap's glog: info with vslam at DEBUG, warnings at INFO, else errors only
    level = 0 if log.isEnabledFor(logging.DEBUG) else 1 if log.isEnabledFor(logging.INFO) else 2
    try:
        plan = plan_cameras(
            root, names, camera_model=model_name, camera_mode=camera_mode, camera_params=known
        )
    except CameraSetupError as exc:
        raise SfmError(str(exc)) from None
    camera = plan.summary()
    camera["intrinsics"] = "estimated" if known is None else "fixed" if fixed else "refined"
    camera["refine_principal_point"] = bool(refine_principal_point)
    summary["camera"] = camera
    out.mkdir(parents=True, exist_ok=True)
    remove_stale(out)
    report = Progress(progress)
    work = Path(tempfile.mkdtemp(prefix=".sfm-work-", dir=out))
    try:
        with _colmap_log_level(level), StopWatcher(should_stop) as stop:
            pycolmap.set_random_seed(seed)
            db = work / "database.db"
            recs = None
            t0 = time.perf_counter()
            try:
                report("extract", 0.0)
                reader, mode, camera["num_cameras"] = import_cameras(db, root, plan)
                _extract(root, db, names, reader, mode, options, report, stop)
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
                    outcome = map_images(
                        mapper,
                        root,
                        db,
                        work / "sparse",
                        len(names),
                        MapperSettings(
                            num_threads=num_threads,
                            seed=seed,
                            fixed_intrinsics=fixed,
                            refine_principal_point=bool(refine_principal_point),
                            init_max_forward_motion=init_max_forward_motion,
                            init_min_tri_angle_deg=init_min_tri_angle_deg,
                        ),
                        report,
                        stop,
                    )
                    recs = outcome.reconstructions
                    summary["mapper"] = outcome.mapper
                    summary["mapper_fallback"] = outcome.fallback
                    timings["map"] = time.perf_counter() - t0
            except InterruptedError:
                stop.stopped = True
            features = _features_per_image(db)
            if keep_database and db.is_file():
                shutil.move(str(db), out / "database.db")
            if stop.stopped or stop.poll():
                summary.update(cancelled_summary(names, timings))
            else:
                report("write", 0.0)
                t0 = time.perf_counter()
                unread = {
                    n: unread_reason(root / n, camera_mode) for n in names if n not in features
                }
                summary.update(
                    write_results(recs or {}, names, features, unread, out, model_format)
                )
                timings["write"] = time.perf_counter() - t0
            camera["final_params"] = [c["params"] for c in summary.get("cameras", [])]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    timings["total"] = time.perf_counter() - t_start
    summary["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    write_json(out / "summary.json", summary)
    report("done", 1.0)
    log.info(
        "SfM %s (%s mapper): %s, %d/%d images registered in %.1f s",
        root,
        mapper,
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
    reader: pycolmap.ImageReaderOptions,
    mode: pycolmap.CameraMode,
    options: dict[str, Any],
    report: Progress,
    stop: StopWatcher,
) -> None:
    """Extract SIFT for the images imported in `db` (`vslam.sfm.cameras.import_cameras`), in
    batches of one image per thread, so progress advances per batch.

    Images pycolmap could not import (unreadable, or a size differing from the shared camera's)
    are not in the database; `unread_reason` explains them in the summary.
    """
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


def _features_per_image(db: Path) -> dict[str, int]:
    """Keypoints per image name in the database (images that failed to load are absent)."""
    if not db.is_file():
        return {}
    with pycolmap.Database.open(str(db)) as database:
        return {
            str(im.name): int(database.num_keypoints_for_image(im.image_id))
            for im in database.read_all_images()
        }
