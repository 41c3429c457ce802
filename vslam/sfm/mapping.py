"""The mapping stage of SfM: pycolmap's incremental mapper or its global mapper (GLOMAP).

Both read the feature database (keypoints, verified two-view geometries) and return pycolmap's
reconstructions by index. `fixed_intrinsics` keeps every camera's focal length, principal point
and extra (distortion) parameters as the database has them, in every bundle adjustment and in
the incremental mapper's image registration; otherwise both mappers refine focal length and
extra parameters and keep the principal point (COLMAP's defaults: it is poorly constrained)
unless `refine_principal_point` asks for it.

Progress and cancellation: the incremental mapper reports every registered image and takes
pycolmap's CancellationToken. `pycolmap.global_mapping` has neither callbacks nor a token, so
its progress is reported at its start and end, a stop is polled just before it and a stop
requested during it is seen when it returns.

Both mappers and all their sub-stages get the run's seed: a run with one thread repeats bit for
bit; with several, pycolmap's parallel stages make runs differ slightly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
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


def map_images(
    mapper: str,
    root: Path,
    db: Path,
    work: Path,
    total: int,
    settings: MapperSettings,
    report: Progress,
    stop: StopWatcher,
) -> dict[int, pycolmap.Reconstruction]:
    """Run `mapper` ("incremental" or "global") on the database `db`; models go below `work`.

    Args:
        root: the image folder (pycolmap reads colours from it).
        total: number of images, for the progress fraction.
    Returns:
        pycolmap's reconstructions by index (empty when nothing could be reconstructed).
    """
    report("map", 0.0)
    work.mkdir(parents=True, exist_ok=True)
    if mapper == "incremental":
        return _incremental(root, db, work, total, settings, report, stop)
    if mapper == "global":
        if stop.poll():
            return {}
        recs = _global(root, db, work, settings)
        report("map", 1.0)
        return recs
    raise ValueError(f"unknown mapper {mapper!r}")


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
