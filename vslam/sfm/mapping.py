"""The mapping stage of SfM: pycolmap's incremental mapper or its global mapper (GLOMAP).

Both read the feature database (keypoints, verified two-view geometries) and return pycolmap's
reconstructions by index. `fixed_intrinsics` keeps every camera's focal length, principal point
and extra (distortion) parameters as the database has them, in every bundle adjustment and in
the incremental mapper's image registration; otherwise both mappers refine focal length and
extra parameters and keep the principal point (COLMAP's defaults: it is poorly constrained)
unless `refine_principal_point` asks for it.

The global mapper is the default (on the Strecha scenes it puts the cameras 3 to 5 times
closer to the ground truth than the incremental one, in less time); when it fails (raises,
reconstructs nothing, or leaves images unregistered) the incremental mapper runs too, and the
model that registers more images is kept (the global one on a tie). `MappingOutcome` says which.

Progress and cancellation: the incremental mapper reports every registered image and takes
pycolmap's CancellationToken. `pycolmap.global_mapping` has neither callbacks nor a token, so
its progress is reported at its start and end, a stop is polled just before it and a stop
requested during it is seen when it returns.

Both mappers and all their sub-stages get the run's seed: a run with one thread repeats bit for
bit; with several, pycolmap's parallel stages make runs differ slightly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import pycolmap

from vslam.sfm.progress import Progress, StopWatcher

log = logging.getLogger(__name__)

Mapper = Literal["incremental", "global"]
MAPPERS: tuple[str, ...] = ("incremental", "global")


@dataclass(frozen=True)
class MapperSettings:
    """What both mappers are given (one run's choices).

    Attributes:
        num_threads: pycolmap threads (-1: all cores).
        seed: random seed of the mapper and all its sub-stages (repeatable runs).
        fixed_intrinsics: do not refine camera intrinsics (known calibration).
        refine_principal_point: also refine the principal point (both mappers' bundle
            adjustments); ignored with `fixed_intrinsics`.
        init_max_forward_motion, init_min_tri_angle_deg: the incremental mapper's initial-pair
            tests (see `run_sfm`); the global mapper has no initial pair.
    """

    num_threads: int = -1
    seed: int = 0
    fixed_intrinsics: bool = False
    refine_principal_point: bool = False
    init_max_forward_motion: float = 0.95
    init_min_tri_angle_deg: float = 16.0


@dataclass
class MappingOutcome:
    """What the mapping stage made.

    Attributes:
        reconstructions: pycolmap's models by index (empty when nothing was reconstructed).
        mapper: the mapper whose models these are ("incremental" or "global").
        fallback: None when the requested mapper's models were kept without a second run;
            otherwise why the incremental mapper also ran (`reason`), the images each mapper
            registered in its largest model (`global_registered`, `incremental_registered`)
            and which was kept (`kept`).
    """

    reconstructions: dict[int, pycolmap.Reconstruction] = field(default_factory=dict)
    mapper: str = "global"
    fallback: dict[str, object] | None = None


def largest_model_size(recs: dict[int, pycolmap.Reconstruction]) -> int:
    """Registered images of the largest model (0 for none)."""
    return max((int(r.num_reg_images()) for r in recs.values()), default=0)


def map_images(
    mapper: str,
    root: Path,
    db: Path,
    work: Path,
    total: int,
    settings: MapperSettings,
    report: Progress,
    stop: StopWatcher,
) -> MappingOutcome:
    """Run `mapper` ("global", with the incremental fallback, or "incremental") on the
    database `db`; models go below `work`.

    Args:
        root: the image folder (pycolmap reads colours from it).
        total: number of images, for the progress fraction.
    """
    report("map", 0.0)
    work.mkdir(parents=True, exist_ok=True)
    if mapper == "incremental":
        recs = _incremental(root, db, work, total, settings, report, stop)
        return MappingOutcome(recs, "incremental")
    if mapper != "global":
        raise ValueError(f"unknown mapper {mapper!r}")
    if stop.poll():
        return MappingOutcome({}, "global")
    with pycolmap.Database.open(str(db)) as database:
        expected = int(database.num_images())  # imported; unreadable files never were
    try:
        recs = _global(root, db, work / "global", settings)
        error = None
    except (RuntimeError, ValueError) as exc:  # pycolmap's failures come as RuntimeError
        recs, error = {}, f"{type(exc).__name__}: {exc}"
    got = largest_model_size(recs)
    if (got >= expected and error is None) or stop.poll():
        report("map", 1.0)
        return MappingOutcome(recs, "global")
    reason = (
        f"the global mapper failed ({error})"
        if error
        else f"the global mapper registered {got} of {expected} images"
    )
    log.warning("%s: running the incremental mapper as well", reason)
    # The fallback is the incremental mapper as it was the default, with the principal point
    # kept: refined, it split a forward drive (kitti_raw_0001, 20 frames) into two models of
    # 11 and 9 images, which the kept principal point registers whole.
    kept_pp = replace(settings, refine_principal_point=False)
    fallback = _incremental(root, db, work / "incremental", total, kept_pp, report, stop)
    again = largest_model_size(fallback)
    kept = "incremental" if again > got else "global"
    log.info("global mapper %d images, incremental %d: keeping the %s model", got, again, kept)
    info = {
        "reason": reason,
        "global_registered": got,
        "incremental_registered": again,
        "kept": kept,
    }
    report("map", 1.0)
    return MappingOutcome(fallback if kept == "incremental" else recs, kept, info)


def _incremental(
    root: Path,
    db: Path,
    work: Path,
    total: int,
    settings: MapperSettings,
    report: Progress,
    stop: StopWatcher,
) -> dict[int, pycolmap.Reconstruction]:
    """Incremental mapping; progress counts registrations reported by pycolmap's callbacks."""
    work.mkdir(parents=True, exist_ok=True)
    seed = int(settings.seed)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(settings.num_threads)
    opts.random_seed = seed
    opts.mapper.random_seed = seed
    opts.triangulation.random_seed = seed
    opts.mapper.init_max_forward_motion = float(settings.init_max_forward_motion)
    opts.mapper.init_min_tri_angle = float(settings.init_min_tri_angle_deg)
    if settings.fixed_intrinsics:
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
    elif settings.refine_principal_point:
        opts.ba_refine_principal_point = True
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


def _global(
    root: Path, db: Path, work: Path, settings: MapperSettings
) -> dict[int, pycolmap.Reconstruction]:
    """Global mapping (GLOMAP: rotation averaging, global positioning, bundle adjustment)."""
    work.mkdir(parents=True, exist_ok=True)
    seed, threads = int(settings.seed), int(settings.num_threads)
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = threads
    opts.random_seed = seed
    m = opts.mapper
    m.num_threads = threads
    m.random_seed = seed
    m.rotation_averaging.random_seed = seed
    m.global_positioning.random_seed = seed
    m.global_positioning.use_gpu = False
    m.bundle_adjustment.ceres.use_gpu = False
    m.retriangulation.random_seed = seed
    if settings.fixed_intrinsics:
        m.bundle_adjustment.refine_focal_length = False
        m.bundle_adjustment.refine_principal_point = False
        m.bundle_adjustment.refine_extra_params = False
    elif settings.refine_principal_point:
        m.bundle_adjustment.refine_principal_point = True
    log.info("global mapping (GLOMAP): no progress until it returns")
    return pycolmap.global_mapping(str(db), str(root), str(work), options=opts)
