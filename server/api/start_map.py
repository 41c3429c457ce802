"""Starting a SLAM job from a saved map: the form's `map` file, or an earlier job's map.npz
(`map_job_id`, a succeeded SLAM job of the caller's tenant).

The map is put next to the job's inputs (`START_MAP` in the job folder, so deleting the earlier
job later does not break the queued one) and checked completely when the job is submitted: a
version-2 vslam map holding a SLAM map, made with the camera of the uploaded sequence. A bad map
is a 422 that names it (never a server path), and never a failed job.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from server import db
from server.api.deps import ServiceContext, find_job
from server.api.errors import ApiError
from server.keys import Principal
from server.options import JobOptions
from server.uploads import ReceivedUpload
from server.workers.common import START_MAP, map_label

__all__ = ["check_start_map", "stage_start_map"]


def stage_start_map(
    ctx: ServiceContext,
    caller: Principal,
    options: JobOptions,
    upload: ReceivedUpload,
    staging: Path,
) -> str | None:
    """Put the start map of a submission into `staging/START_MAP` (an uploaded one is there
    already); returns how to name it, or None when the job starts without a map.

    Raises:
        ApiError: 422 both a `map` file and `map_job_id`, a map for an SfM job, `localize_only`
            without a map, a `map_job_id` that names no SLAM job of the caller's tenant (the
            same answer for another tenant's job, so its existence does not leak), a job that
            has not succeeded or has no map.
    """
    has_file = upload.map_filename is not None
    if has_file and options.map_job_id is not None:
        raise ApiError(
            422,
            "bad_options",
            "give the start map either as the `map` file or as `map_job_id`, not both",
        )
    if has_file and options.mode != "slam":
        raise ApiError(422, "bad_options", "a `map` file only applies to mode 'slam'")
    if has_file:
        return f"the uploaded map {upload.map_filename!r}"
    job_id = options.map_job_id
    if job_id is None:
        if options.localize_only:
            raise ApiError(
                422,
                "bad_options",
                "localize_only needs a start map: a `map` file or `map_job_id`",
            )
        return None
    job = find_job(ctx, job_id, caller)
    if job is None:
        raise ApiError(422, "unknown_map_job", f"map_job_id: no job {job_id!r}")
    if job["mode"] != "slam":
        raise ApiError(
            422, "unknown_map_job", f"map_job_id: job {job_id} is an SfM job; it has no SLAM map"
        )
    if job["state"] != db.SUCCEEDED:
        raise ApiError(
            422,
            "unknown_map_job",
            f"map_job_id: job {job_id} is {job['state']}; only a succeeded SLAM job has a map",
        )
    source = ctx.jobs.results_dir(job_id) / "map.npz"
    try:
        shutil.copyfile(source, staging / START_MAP)
    except FileNotFoundError:
        raise ApiError(422, "invalid_map", f"map_job_id: job {job_id} has no map.npz") from None
    return map_label(options.model_dump())


def check_start_map(staged: Path, sequence_root: Path, label: str) -> None:
    """Load the staged map as `vslam run --map` does and check it fits the sequence's camera.

    Raises:
        ApiError: 422 `map_camera_mismatch` (another calibration; both are given) or
            `invalid_map` (not a vslam map, corrupt, a newer format, a version-1 map without
            descriptors, no keyframes, inconsistent), the message naming the map by `label`.
    """
    from vslam.io import open_sequence
    from vslam.map.reuse import MapCameraMismatch, load_slam_map
    from vslam.mapio import MapFormatError

    camera = open_sequence(sequence_root).camera

    def named(message: str) -> str:
        for form in (str(staged.resolve()), str(staged)):
            message = message.replace(form, label)
        return message

    try:
        load_slam_map(staged, camera)
    except MapCameraMismatch as exc:
        raise ApiError(422, "map_camera_mismatch", named(str(exc))) from None
    except MapFormatError as exc:
        raise ApiError(422, "invalid_map", named(str(exc))) from None
