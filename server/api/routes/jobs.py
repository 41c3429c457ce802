"""Batch jobs: upload, list, status, cancel, delete, results and the events WebSocket.

POST   /v1/jobs                       multipart: file=<zip>, options=<JSON JobOptions>
                                      (mode "slam": stereo sequence; "sfm": image set)
GET    /v1/jobs?limit=&offset=&state=&mode=
GET    /v1/jobs/{id}
POST   /v1/jobs/{id}/cancel
DELETE /v1/jobs/{id}
GET    /v1/jobs/{id}/trajectory?format=tum|kitti|euroc[&keyframes=true]
GET    /v1/jobs/{id}/map.ply | /summary | /moving_objects.json | /results.zip
WS     /v1/jobs/{id}/events
"""

from __future__ import annotations

import asyncio
import logging
import os
import uuid
from contextlib import suppress
from functools import partial
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import ValidationError
from starlette.websockets import WebSocket, WebSocketDisconnect

from server import db
from server.api.deps import (
    Caller,
    Ctx,
    Job,
    ServiceContext,
    authenticate,
    find_job,
    job_or_404,
    upload_limits,
)
from server.api.errors import ERRORS, ApiError, busy, errors_text, invalid, too_many
from server.api.start_map import check_start_map, stage_start_map
from server.auth import authorize_websocket, deny
from server.models import ErrorBody, JobList, JobMode, JobOut, JobState, job_out, results_kind
from server.options import JobOptions, pipeline_config
from server.uploads import (
    Limits,
    UploadError,
    extract_zip,
    locate_images,
    locate_sequence,
    open_and_validate,
    receive_upload,
    relative_message,
    remove_tree,
    validate_images,
)
from server.workers.common import RESULTS_ZIP, START_MAP
from vslam.config import layout_preset

log = logging.getLogger(__name__)

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(authenticate)])
#: WebSockets authenticate in their handler (a refused handshake is answered before `accept`).
streams = APIRouter(tags=["jobs"])

#: Largest `offset` of a job listing (SQLite integers are 64-bit; no store holds this many).
MAX_OFFSET = 10**9
#: The 200 of a trajectory download: TUM and KITTI are text, EuRoC is CSV.
TRAJECTORY_CONTENT = {
    "description": "The trajectory file.",
    "content": {
        "text/plain": {"schema": {"type": "string"}},
        "text/csv": {"schema": {"type": "string"}},
    },
}
_TRAJECTORY_FILES = {
    "tum": ("trajectory_tum.txt", "text/plain"),
    "kitti": ("trajectory_kitti.txt", "text/plain"),
    "euroc": ("trajectory_euroc.csv", "text/csv"),
}


def _prepare_upload(
    staging: Path, options: JobOptions, limits: Limits, start_map: str | None = None
) -> dict[str, Any]:
    """Extract, locate and fully validate an upload (runs in a thread); `start_map` names the
    staged start map (`stage_start_map`), checked against the sequence's camera."""
    from vslam.io import SequenceError

    dest = staging / "sequence"
    extracted = extract_zip(staging / "upload.zip", dest, limits)
    (staging / "upload.zip").unlink(missing_ok=True)
    if options.mode == "sfm":
        root = locate_images(dest)
        try:
            names = validate_images(root)
        except SequenceError as exc:
            raise ApiError(422, "invalid_images", relative_message(str(exc), dest)) from None
        if options.camera_params is not None:
            check_known_camera(root, names, options.camera_params)
        return {
            "layout": "images",
            "preset": None,
            "frames": len(names),
            "sequence_path": str(root.relative_to(staging)),
            "extracted": extracted,
        }
    try:
        root, layout = locate_sequence(dest)
    except SequenceError as exc:
        raise ApiError(422, "unknown_layout", relative_message(str(exc), dest)) from None
    try:
        frames, _ = open_and_validate(root, options.max_frames)
    except (SequenceError, ValueError) as exc:
        raise ApiError(422, "invalid_sequence", relative_message(str(exc), dest)) from None
    preset = options.preset or layout_preset(layout)
    try:
        pipeline_config(options.model_dump(), preset)
    except ValueError as exc:  # ConfigError included
        raise ApiError(422, "bad_options", f"invalid options: {exc}") from None
    if start_map is not None:
        check_start_map(staging / START_MAP, root, start_map)
    return {
        "layout": layout,
        "preset": preset,
        "frames": frames,
        "sequence_path": str(root.relative_to(staging)),
        "extracted": extracted,
    }


def check_known_camera(root: Path, names: list[str], params: list[float]) -> None:
    """422 unless the SfM images come from one camera (size and EXIF, as `run_sfm`'s "auto"
    camera mode groups them) whose image contains the principal point of `params`."""
    from vslam.io.intrinsics import (
        IntrinsicsError,
        check_camera_params,
        describe_camera,
        group_images,
    )

    groups, keys = group_images(root, names)
    if len(groups) > 1:
        found = "; ".join(
            f"{len(g)} x {describe_camera(k)}" for g, k in zip(groups, keys, strict=True)
        )
        raise ApiError(
            422,
            "bad_options",
            f"invalid options: camera_params describe one camera, but the images come from "
            f"{len(groups)} cameras ({found})",
        )
    width, height = keys[0][:2] if keys[0] else (None, None)
    try:
        check_camera_params(params, width, height)
    except IntrinsicsError as exc:
        raise ApiError(422, "bad_options", f"invalid options: camera_params: {exc}") from None


_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "Zip of a KITTI (odometry or raw), EuRoC or vslam-folder"
                            " sequence (mode slam) or of monocular images (mode sfm), at the root"
                            " or inside one top-level folder.",
                        },
                        "map": {
                            "type": "string",
                            "format": "binary",
                            "description": "Optional, mode slam: a map.npz written by `vslam "
                            "run` (format 2) to start from, made with the sequence's camera. "
                            "An earlier job's map is named by `map_job_id` in the options "
                            "instead.",
                        },
                        "options": {
                            "type": "string",
                            "description": "JSON JobOptions, e.g. "
                            '{"preset": "kitti", "max_frames": 100, "backend": true, '
                            '"keyframes": {"max_gap": 8}} or '
                            '{"mode": "sfm", "matching": "exhaustive", "max_image_size": 1200}',
                        },
                    },
                }
            }
        },
    }
}


def _fsync_tree(folder: Path) -> None:
    """Flush every file and folder under `folder`, and the entry of `folder` in its parent, to
    disk (the job's inputs are as durable as its record)."""
    paths = [*folder.rglob("*"), folder, folder.parent]
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _queue_full(queued: int, tenant: bool) -> ApiError:
    """The 429 of a full queue: the tenant's own count, never the server's (it includes other
    tenants' jobs)."""
    if tenant:
        return busy(
            "queue_full", f"{queued} of your jobs are queued (the per-tenant limit); try later"
        )
    return busy("queue_full", "the server's job queue is full; try again later")


@router.post(
    "",
    status_code=202,
    response_model=JobOut,
    openapi_extra=_UPLOAD_BODY,
    responses={
        **ERRORS,
        400: {"model": ErrorBody, "description": "Not a zip, empty, unsafe member names."},
        413: {"model": ErrorBody, "description": "Upload, uncompressed size or file count limit."},
        415: {"model": ErrorBody, "description": "Not a multipart/form-data body."},
        422: invalid(
            "Unknown layout, bad sequence, too few or corrupt images (sfm), bad options, or a "
            "start map (`map` file or `map_job_id`) that is unusable, of another camera or not "
            "a succeeded SLAM job of the caller."
        ),
        429: too_many("Too many queued jobs (`VSLAM_MAX_QUEUED_JOBS`)."),
    },
)
async def submit_job(
    request: Request,
    ctx: Ctx,
    caller: Caller,
    limits: Annotated[Limits, Depends(upload_limits)],
) -> JSONResponse:
    """Upload a zipped sequence (or, with `"mode": "sfm"`, a zipped set of monocular images);
    it is validated completely (every image decoded) before it is queued. A SLAM job can start
    from a saved map: a `map` file in the form, or `map_job_id` in the options."""
    settings = ctx.settings
    # Refused before the upload is read when the queue is full already; the limit itself is
    # enforced when the job is inserted (concurrent uploads pass this check together).
    mine = await asyncio.to_thread(ctx.store.count, db.QUEUED, owner=caller.name)
    if mine >= settings.max_queued_jobs_per_tenant:
        raise _queue_full(mine, tenant=True)
    queued = await asyncio.to_thread(ctx.store.count, db.QUEUED)
    if queued >= settings.max_queued_jobs:
        raise _queue_full(queued, tenant=False)
    job_id = uuid.uuid4().hex
    staging = settings.uploads_dir / job_id
    staging.mkdir(parents=True)
    try:
        upload = await receive_upload(
            request.headers.get("content-type"),
            request.headers.get("content-length"),
            request.stream(),
            staging / "upload.zip",
            limits,
            map_path=staging / START_MAP,
        )
        try:
            options = JobOptions.model_validate_json(upload.options or "{}")
        except ValidationError as exc:
            raise ApiError(422, "bad_options", f"invalid options: {errors_text(exc)}") from None
        start_map = await asyncio.to_thread(stage_start_map, ctx, caller, options, upload, staging)
        async with ctx.validation:
            prepared = await asyncio.to_thread(_prepare_upload, staging, options, limits, start_map)
        job_dir = ctx.jobs.job_dir(job_id)
        job_dir.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, job_dir)
        await asyncio.to_thread(_fsync_tree, job_dir)  # a 202 survives a power cut
        extracted = prepared["extracted"]
        create = partial(
            ctx.store.create,
            job_id,
            name=upload.filename,
            layout=prepared["layout"],
            preset=prepared["preset"],
            options=options.model_dump(exclude_defaults=True),
            sequence_path=prepared["sequence_path"],
            frames_total=prepared["frames"],
            input_bytes=upload.size,
            input_files=extracted.files,
            ignored_files=extracted.ignored,
            mode=options.mode,
            owner=caller.name,
            max_queued=settings.max_queued_jobs,
            max_queued_owner=settings.max_queued_jobs_per_tenant,
        )
        try:
            job = await asyncio.to_thread(create)
        except db.QueueFull as exc:
            remove_tree(job_dir)
            raise _queue_full(exc.queued, exc.tenant) from None
    except UploadError as exc:
        raise ApiError(exc.status, exc.code, exc.message) from None
    finally:
        remove_tree(staging)
    ctx.jobs.wake()
    log.info(
        "job %s queued: %s job, %s, %s layout, %d frames, preset %s",
        job_id,
        options.mode,
        upload.filename,
        prepared["layout"],
        prepared["frames"],
        prepared["preset"],
    )
    return JSONResponse(job_out(job), status_code=202, headers={"Location": f"/v1/jobs/{job_id}"})


@router.get("", response_model=JobList, responses=ERRORS)
def list_jobs(
    ctx: Ctx,
    caller: Caller,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    state: JobState | None = None,
    mode: JobMode | None = None,
) -> dict[str, Any]:
    """The caller's jobs (an admin's: every tenant's), newest first (optionally only those in
    `state` / of `mode`)."""
    items, total = ctx.store.list_jobs(
        limit=limit, offset=offset, state=state, mode=mode, owner=caller.scope
    )
    next_offset = offset + len(items) if offset + len(items) < total else None
    return {
        "items": [job_out(j) for j in items],
        "total": total,
        "limit": limit,
        "offset": offset,
        "next_offset": next_offset,
    }


@router.get("/{job_id}", response_model=JobOut, responses=ERRORS)
def get_job(job: Job) -> dict[str, Any]:
    """Status, progress, counts, timing and error message of a job."""
    return job_out(job)


@router.post(
    "/{job_id}/cancel",
    response_model=JobOut,
    status_code=202,
    responses={**ERRORS, 409: {"model": ErrorBody, "description": "The job already ended."}},
)
def cancel_job(job: Job, ctx: Ctx, caller: Caller) -> JSONResponse:
    """Cancel a queued job (at once) or a running one (it stops after the current frame; an SfM
    job within about a second, or after feature matching when it is matching).
    202 while the cancellation is under way, 200 if the job is already canceled."""
    job_id = job["id"]
    if job["state"] == db.CANCELED:
        return JSONResponse(job_out(job), status_code=200)
    if job["state"] in db.TERMINAL:
        raise ApiError(409, "already_finished", f"job {job_id} already {job['state']}")
    outcome = ctx.jobs.cancel(job_id)
    job = job_or_404(job_id, ctx, caller)  # read again
    if outcome == "not_active" and job["state"] in (db.SUCCEEDED, db.FAILED):
        raise ApiError(409, "already_finished", f"job {job_id} already {job['state']}")
    return JSONResponse(job_out(job), status_code=200 if job["state"] == db.CANCELED else 202)


@router.delete("/{job_id}", status_code=204, responses=ERRORS)
def delete_job(job: Job, ctx: Ctx) -> Response:
    """Delete a job and every file it has (a running job is stopped first)."""
    job_id = job["id"]
    ctx.viewers.close(job_id)
    ctx.jobs.abort(job_id)
    ctx.store.delete(job_id)
    remove_tree(ctx.jobs.job_dir(job_id))
    log.info("job %s deleted", job_id)
    return Response(status_code=204)


def result_file(ctx: ServiceContext, job: dict[str, Any], name: str) -> Path:
    """A result file of a succeeded job, or of a failed SfM job whose partial results are kept
    (its `results` is "partial"; its summary says complete=false)."""
    job_id = job["id"]
    if results_kind(job) is None:
        raise ApiError(
            409,
            "no_results",
            f"job {job_id} is {job['state']}; only a succeeded job (or a failed SfM job with "
            "partial results) has results",
        )
    path = ctx.jobs.results_dir(job_id) / name
    if not path.is_file():
        raise ApiError(404, "not_found", f"job {job_id} has no {name}")
    return path


_RESULT_ERRORS = {
    **ERRORS,
    409: {"model": ErrorBody, "description": "The job has no results (not succeeded)."},
}


@router.get(
    "/{job_id}/trajectory",
    response_class=FileResponse,
    responses={**_RESULT_ERRORS, 200: TRAJECTORY_CONTENT},
)
def job_trajectory(
    job: Job,
    ctx: Ctx,
    format: Literal["tum", "kitti", "euroc"] = "tum",  # noqa: A002
    keyframes: bool = False,
) -> Response:
    """The estimated trajectory: every frame, or (`keyframes=true`, SLAM jobs) the keyframes.

    SfM jobs: one row per registered image, in image-name order; the TUM timestamp (and the
    EuRoC one, in ns) is the image's index in that order, the scale arbitrary. They have no
    keyframes (404)."""
    if keyframes and job["mode"] == "sfm":
        raise ApiError(404, "not_found", f"job {job['id']} is an SfM job: it has no keyframes")
    name, media = _TRAJECTORY_FILES[format]
    if keyframes:
        path = result_file(ctx, job, "keyframes_tum.txt")
        name = name.replace("trajectory", "keyframes")
        if format != "tum":
            return Response(
                _keyframes_as(path, format),
                media_type=media,
                headers={"Content-Disposition": f'attachment; filename="{job["id"]}_{name}"'},
            )
    else:
        path = result_file(ctx, job, name)
    return FileResponse(path, media_type=media, filename=f"{job['id']}_{name}")


def _keyframes_as(path: Path, format: str) -> bytes:  # noqa: A002
    """The keyframe trajectory of `path` (TUM) written as `format` ("kitti" or "euroc")."""
    from vslam.io import read_tum, trajectory_bytes

    trajectory = read_tum(path)
    return trajectory_bytes(format, trajectory.poses, trajectory.timestamps)


@router.get("/{job_id}/map.ply", response_class=FileResponse, responses=_RESULT_ERRORS)
def job_map(job: Job, ctx: Ctx) -> FileResponse:
    """The landmark map (SfM: the 3D points, with colours) as a binary PLY point cloud."""
    path = result_file(ctx, job, "map.ply")
    return FileResponse(
        path, media_type="application/octet-stream", filename=f"{job['id']}_map.ply"
    )


@router.get("/{job_id}/summary", responses=_RESULT_ERRORS)
def job_summary(job: Job, ctx: Ctx) -> FileResponse:
    """summary.json: counts, fps, stage timings; ATE/RPE/drift when there is ground truth.
    SfM jobs: `status`, `complete`, `registered_images`, `total_images`, `unregistered_images`
    (with reasons), `mean_reprojection_error_px`, cameras, timings."""
    return FileResponse(result_file(ctx, job, "summary.json"), media_type="application/json")


@router.get("/{job_id}/moving_objects.json", responses=_RESULT_ERRORS)
def job_moving_objects(job: Job, ctx: Ctx) -> FileResponse:
    """moving_objects.json of a SLAM job: `points_per_object` and `frames`, one entry per frame
    with moving objects (and the frame after one was last seen): index, timestamp, objects
    [{id, centroid, extent, velocity, speed_mps, num_points, age, points (at most
    points_per_object world points)}], ended (ids of the previous frame's objects not in this
    one). SfM jobs have none (404)."""
    from vslam.pipeline.movers import MOVING_OBJECTS_FILE

    path = result_file(ctx, job, MOVING_OBJECTS_FILE)
    return FileResponse(
        path, media_type="application/json", filename=f"{job['id']}_{MOVING_OBJECTS_FILE}"
    )


@router.get("/{job_id}/results.zip", response_class=FileResponse, responses=_RESULT_ERRORS)
def job_results(job: Job, ctx: Ctx) -> FileResponse:
    """Everything `vslam run` writes (plus the EuRoC trajectory), zipped; for SfM jobs what
    `vslam sfm` writes, including the COLMAP model in `sparse/0/`."""
    path = result_file(ctx, job, RESULTS_ZIP)
    return FileResponse(path, media_type="application/zip", filename=f"{job['id']}_results.zip")


async def _until_disconnect(websocket: WebSocket) -> None:
    """Read (and ignore) what the client sends until it disconnects."""
    with suppress(WebSocketDisconnect, RuntimeError):
        while (await websocket.receive())["type"] != "websocket.disconnect":
            pass


@streams.websocket("/v1/jobs/{job_id}/events")
async def job_events(websocket: WebSocket, job_id: str) -> None:
    """Job events: first `{"type": "state", "job": ...}` (the current record), then `progress`,
    `pose`, `keyframe`, `map`, `lost`, `loop_closed`, `relocalized`, `relocalization_failed`,
    `moving_objects` and `state` events; closed after the terminal state. SfM jobs send
    `progress` (`stage`, `fraction`, `frames_total`) and `state` events only.

    `loop_closed`: query_frame, match_frame, inliers, fused, correction_m, correction_deg,
    keyframes_moved, update_ms, method ("isam2" | "pose_graph"), keyframes {frame index: 4x4
    world_from_cam} of the keyframes it moved. `relocalized`: index, timestamp, match_frame,
    inliers, attempts, world_from_cam 4x4, tum. `relocalization_failed`: index, timestamp,
    attempts, reason. `moving_objects` (a frame with independently moving objects, or the one
    after one was last seen): index, timestamp, objects [{id, centroid, extent, velocity
    (world frame, metres, m/s), speed_mps, num_points, age, points (a bounded subsample of its
    world points)}], ended (ids of the previous frame's objects not in this one)."""
    caller = await authorize_websocket(websocket)
    if caller is None:
        return
    ctx: ServiceContext = websocket.app.state.ctx
    if await asyncio.to_thread(find_job, ctx, job_id, caller) is None:
        await deny(websocket, 404, f"no job {job_id!r}", "not_found")
        return
    sub = ctx.hub.subscribe(job_id)  # before reading the state: no event falls in between
    watcher: asyncio.Task | None = None
    try:
        await websocket.accept()
        job = await asyncio.to_thread(ctx.store.get, job_id)
        if job is None:
            await websocket.close(1000, "job deleted")
            return
        await websocket.send_json({"type": "state", "job": job_out(job)})
        if job["state"] in db.TERMINAL:
            await websocket.close(1000)
            return
        placement = ctx.jobs.placement(job_id)  # a late subscriber learns where it runs too
        if placement is not None:
            await websocket.send_json(placement)
        watcher = asyncio.create_task(_until_disconnect(websocket))
        while True:
            getter = asyncio.ensure_future(sub.queue.get())
            done, _ = await asyncio.wait(
                {getter, watcher}, timeout=1.0, return_when=asyncio.FIRST_COMPLETED
            )
            if watcher in done:
                getter.cancel()
                return
            if getter not in done:  # quiet: make sure the job did not end unnoticed
                getter.cancel()
                job = await asyncio.to_thread(ctx.store.get, job_id)
                if job is None or job["state"] in db.TERMINAL:
                    if job is not None:
                        await websocket.send_json({"type": "state", "job": job_out(job)})
                    await websocket.close(1000)
                    return
                continue
            event = getter.result()
            await websocket.send_json(event)
            if event.get("type") == "state" and event["job"]["state"] in db.TERMINAL:
                await websocket.close(1000)
                return
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass
    finally:
        ctx.hub.unsubscribe(sub)
        if watcher is not None:
            watcher.cancel()
