"""The FastAPI application: `create_app(settings)` wires the job store, the worker processes,
the live sessions and every route.

Routes (all but `/healthz` need the API token when one is configured):

    GET    /healthz
    GET    /docs, /openapi.json
    POST   /v1/jobs                       multipart: file=<zip>, options=<JSON JobOptions>
                                          (mode "slam": stereo sequence; "sfm": image set)
    GET    /v1/jobs?limit=&offset=&state=&mode=
    GET    /v1/jobs/{id}
    POST   /v1/jobs/{id}/cancel
    DELETE /v1/jobs/{id}
    GET    /v1/jobs/{id}/trajectory?format=tum|kitti|euroc[&keyframes=true]
    GET    /v1/jobs/{id}/map.ply | /summary | /results.zip | /viewer
    WS     /v1/jobs/{id}/events
    POST   /v1/sessions                   JSON SessionCreate
    GET    /v1/sessions, /v1/sessions/{id}
    GET    /v1/sessions/{id}/trajectory?format=tum|kitti|euroc, /v1/sessions/{id}/map.ply
    DELETE /v1/sessions/{id}
    WS     /v1/sessions/{id}/stream
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import quote

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.websockets import WebSocket, WebSocketDisconnect

from server import db
from server.auth import authorize_websocket, deny, require_token
from server.db import JobStore
from server.events import EventHub
from server.jobs import JobManager, LiveViewer
from server.models import (
    ErrorBody,
    JobList,
    JobMode,
    JobOut,
    JobState,
    SessionOut,
    job_out,
    results_kind,
)
from server.options import LAYOUT_PRESETS, JobOptions, SessionCreate, pipeline_config
from server.sessions import (
    CLOSE,
    FramingError,
    SessionError,
    SessionManager,
    TooManySessions,
    parse_frame,
)
from server.settings import Settings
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
from server.viewers import ViewerRegistry
from server.worker import RESULTS_ZIP

log = logging.getLogger(__name__)

_ID = re.compile(r"^[0-9a-f]{32}$")
_STATUS_CODES = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    422: "invalid_request",
    429: "too_many",
}
_TRAJECTORY_FILES = {
    "tum": ("trajectory_tum.txt", "text/plain"),
    "kitti": ("trajectory_kitti.txt", "text/plain"),
    "euroc": ("trajectory_euroc.csv", "text/csv"),
}


class ApiError(Exception):
    """An error answered as `{"detail": message, "code": code}` with `status`."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


@dataclass
class ServiceContext:
    settings: Settings
    store: JobStore
    hub: EventHub
    jobs: JobManager
    sessions: SessionManager
    validation: asyncio.Semaphore
    viewers: ViewerRegistry


def _ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


Ctx = Annotated[ServiceContext, Depends(_ctx)]
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "Missing or invalid API token."},
    404: {"model": ErrorBody, "description": "No such job or session."},
}


def _limits(settings: Settings) -> Limits:
    return Limits(
        max_upload_bytes=settings.max_upload_bytes,
        max_uncompressed_bytes=settings.max_uncompressed_bytes,
        max_files=settings.max_files,
        max_field_bytes=settings.max_options_bytes,
    )


def _job_or_404(ctx: ServiceContext, job_id: str) -> dict[str, Any]:
    job = ctx.store.get(job_id) if _ID.match(job_id) else None
    if job is None:
        raise ApiError(404, "not_found", f"no job {job_id!r}")
    return job


def _prepare_upload(staging: Path, options: JobOptions, limits: Limits) -> dict[str, Any]:
    """Extract, locate and fully validate an upload (runs in a thread)."""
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
    preset = options.preset or LAYOUT_PRESETS.get(layout, "default")
    try:
        pipeline_config(options.model_dump(), preset)
    except (ValueError, KeyError) as exc:
        raise ApiError(422, "bad_options", f"invalid options: {exc}") from None
    return {
        "layout": layout,
        "preset": preset,
        "frames": frames,
        "sequence_path": str(root.relative_to(staging)),
        "extracted": extracted,
    }


# ---------------------------------------------------------------------------- jobs
jobs = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(require_token)])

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
                            "description": "Zip of a KITTI, EuRoC or vslam-folder sequence "
                            "(mode slam) or of monocular images (mode sfm), at the root or "
                            "inside one top-level folder.",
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


@jobs.post(
    "",
    status_code=202,
    response_model=JobOut,
    openapi_extra=_UPLOAD_BODY,
    responses={
        **ERRORS,
        400: {"model": ErrorBody, "description": "Not a zip, empty, unsafe member names."},
        413: {"model": ErrorBody, "description": "Upload, uncompressed size or file count limit."},
        415: {"model": ErrorBody, "description": "Not a multipart/form-data body."},
        422: {
            "model": ErrorBody,
            "description": "Unknown layout, bad sequence, too few or corrupt images (sfm) or "
            "bad options.",
        },
        429: {"model": ErrorBody, "description": "Too many queued jobs."},
    },
)
async def submit_job(request: Request, ctx: Ctx) -> JSONResponse:
    """Upload a zipped sequence (or, with `"mode": "sfm"`, a zipped set of monocular images);
    it is validated completely (every image decoded) before it is queued."""
    settings = ctx.settings
    queued = await asyncio.to_thread(ctx.store.count, db.QUEUED)
    if queued >= settings.max_queued_jobs:
        raise ApiError(429, "queue_full", f"{queued} jobs are queued; try again later")
    job_id = uuid.uuid4().hex
    staging = settings.uploads_dir / job_id
    staging.mkdir(parents=True)
    try:
        limits = _limits(settings)
        upload = await receive_upload(
            request.headers.get("content-type"),
            request.headers.get("content-length"),
            request.stream(),
            staging / "upload.zip",
            limits,
        )
        try:
            options = JobOptions.model_validate_json(upload.options or "{}")
        except ValidationError as exc:
            raise ApiError(422, "bad_options", f"invalid options: {_errors_text(exc)}") from None
        async with ctx.validation:
            prepared = await asyncio.to_thread(_prepare_upload, staging, options, limits)
        job_dir = ctx.jobs.job_dir(job_id)
        job_dir.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, job_dir)
        extracted = prepared["extracted"]
        job = await asyncio.to_thread(
            lambda: ctx.store.create(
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
            )
        )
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


@jobs.get("", response_model=JobList, responses=ERRORS)
def list_jobs(
    ctx: Ctx,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0)] = 0,
    state: JobState | None = None,
    mode: JobMode | None = None,
) -> dict[str, Any]:
    """Jobs, newest first (optionally only those in `state` / of `mode`)."""
    items, total = ctx.store.list_jobs(limit=limit, offset=offset, state=state, mode=mode)
    next_offset = offset + len(items) if offset + len(items) < total else None
    return {
        "items": [job_out(j) for j in items],
        "total": total,
        "limit": limit,
        "offset": offset,
        "next_offset": next_offset,
    }


@jobs.get("/{job_id}", response_model=JobOut, responses=ERRORS)
def get_job(job_id: str, ctx: Ctx) -> dict[str, Any]:
    """Status, progress, counts, timing and error message of a job."""
    return job_out(_job_or_404(ctx, job_id))


@jobs.post(
    "/{job_id}/cancel",
    response_model=JobOut,
    status_code=202,
    responses={**ERRORS, 409: {"model": ErrorBody, "description": "The job already ended."}},
)
def cancel_job(job_id: str, ctx: Ctx) -> JSONResponse:
    """Cancel a queued job (at once) or a running one (it stops after the current frame; an SfM
    job within about a second, or after feature matching when it is matching).
    202 while the cancellation is under way, 200 if the job is already canceled."""
    job = _job_or_404(ctx, job_id)
    if job["state"] == db.CANCELED:
        return JSONResponse(job_out(job), status_code=200)
    if job["state"] in db.TERMINAL:
        raise ApiError(409, "already_finished", f"job {job_id} already {job['state']}")
    outcome = ctx.jobs.cancel(job_id)
    job = _job_or_404(ctx, job_id)
    if outcome == "not_active" and job["state"] in (db.SUCCEEDED, db.FAILED):
        raise ApiError(409, "already_finished", f"job {job_id} already {job['state']}")
    return JSONResponse(job_out(job), status_code=200 if job["state"] == db.CANCELED else 202)


@jobs.delete("/{job_id}", status_code=204, responses=ERRORS)
def delete_job(job_id: str, ctx: Ctx) -> Response:
    """Delete a job and every file it has (a running job is stopped first)."""
    _job_or_404(ctx, job_id)
    ctx.viewers.close(job_id)
    ctx.jobs.abort(job_id)
    ctx.store.delete(job_id)
    remove_tree(ctx.jobs.job_dir(job_id))
    log.info("job %s deleted", job_id)
    return Response(status_code=204)


def _result(ctx: ServiceContext, job_id: str, name: str) -> Path:
    """A result file of a succeeded job, or of a failed SfM job whose partial results are kept
    (its `results` is "partial"; its summary says complete=false)."""
    return _result_of(ctx, _job_or_404(ctx, job_id), name)


def _result_of(ctx: ServiceContext, job: dict[str, Any], name: str) -> Path:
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


@jobs.get(
    "/{job_id}/trajectory",
    response_class=FileResponse,
    responses={**_RESULT_ERRORS, 200: {"content": {"text/plain": {}}}},
)
def job_trajectory(
    job_id: str,
    ctx: Ctx,
    format: Literal["tum", "kitti", "euroc"] = "tum",  # noqa: A002
    keyframes: bool = False,
) -> FileResponse:
    """The estimated trajectory (every frame, or only the keyframes in TUM format).

    SfM jobs: one row per registered image, in image-name order; the TUM timestamp (and the
    EuRoC one, in ns) is the image's index in that order, the scale arbitrary."""
    job = _job_or_404(ctx, job_id)
    if keyframes:
        if format != "tum":
            raise ApiError(422, "invalid_request", "keyframes=true is only available as tum")
        if job["mode"] == "sfm":
            raise ApiError(422, "invalid_request", "keyframes=true applies to SLAM jobs only")
        name, media = "keyframes_tum.txt", "text/plain"
    else:
        name, media = _TRAJECTORY_FILES[format]
    path = _result_of(ctx, job, name)
    return FileResponse(path, media_type=media, filename=f"{job_id}_{name}")


@jobs.get("/{job_id}/map.ply", response_class=FileResponse, responses=_RESULT_ERRORS)
def job_map(job_id: str, ctx: Ctx) -> FileResponse:
    """The landmark map (SfM: the 3D points, with colours) as a binary PLY point cloud."""
    path = _result(ctx, job_id, "map.ply")
    return FileResponse(path, media_type="application/octet-stream", filename=f"{job_id}_map.ply")


_VIEWER_ERRORS = {
    **ERRORS,
    409: {
        "model": ErrorBody,
        "description": "No viewer now: the job is queued, failed or canceled, or its live "
        "viewer is disabled, starting, unavailable or closing.",
    },
}
LIVE_VIEWER_WAIT_S = 10.0


async def _live_viewer(ctx: ServiceContext, job_id: str) -> LiveViewer | None:
    """The running job's live viewer, waiting (a little) while its worker starts it; None when
    the job is not running (any more)."""
    deadline = asyncio.get_running_loop().time() + LIVE_VIEWER_WAIT_S
    while True:
        live = await asyncio.to_thread(ctx.jobs.live_viewer, job_id)  # takes the jobs' lock
        if live is None or live.state != "starting":
            return live
        if asyncio.get_running_loop().time() >= deadline:
            return live
        await asyncio.sleep(0.05)


@jobs.get("/{job_id}/viewer", responses=_VIEWER_ERRORS)
async def job_viewer(job_id: str, ctx: Ctx) -> JSONResponse:
    """A browser viewer (viser) of the job: `{"job_id", "url", "live"}`.

    A running SLAM job: its live viewer (`live: true`), served by the worker running the job
    (on `VSLAM_VIEWER_HOST`, a free port) from the moment the job starts until it ends, then
    closed; turned off by `VSLAM_LIVE_VIEWER=false`. A succeeded job (`live: false`): one
    viewer of its results, started on first request in the API process and kept until the job
    is deleted or more than `VSLAM_MAX_VIEWERS` are open. SfM jobs show their registered
    cameras and points (no keyframes; arbitrary scale) once they have results; a failed SfM
    job with a partial model shows that model. 409 for a queued, failed or canceled job.
    """
    job = _job_or_404(ctx, job_id)
    if job["mode"] == "slam" and job["state"] == db.QUEUED:
        raise ApiError(409, "job_queued", f"job {job_id} is queued; its viewer starts when it runs")
    if job["mode"] == "slam" and job["state"] == db.RUNNING:
        if not ctx.settings.live_viewer:
            raise ApiError(
                409,
                "live_viewer_disabled",
                f"job {job_id} is running and the live viewer is disabled "
                "(VSLAM_LIVE_VIEWER=false); its viewer opens when it has succeeded",
            )
        live = await _live_viewer(ctx, job_id)
        if live is not None:
            if live.state == "live":
                return JSONResponse({"job_id": job_id, "url": live.url, "live": True})
            if live.state == "unavailable":
                raise ApiError(
                    409, "no_viewer", f"the live viewer of job {job_id} did not start: {live.note}"
                )
            if live.state == "closed":
                raise ApiError(
                    409,
                    "viewer_closed",
                    f"job {job_id} is finishing; its live viewer is closed (retry for the "
                    "viewer of its results once it has succeeded)",
                )
            raise ApiError(
                409, "viewer_starting", f"the live viewer of job {job_id} is starting; retry"
            )
        job = _job_or_404(ctx, job_id)  # it ended meanwhile
    _result_of(ctx, job, "trajectory_tum.txt")
    try:
        url = await asyncio.to_thread(ctx.viewers.url_for, job_id, ctx.jobs.results_dir(job_id))
    except (FileNotFoundError, ValueError) as exc:
        message = relative_message(str(exc), ctx.jobs.results_dir(job_id))
        raise ApiError(409, "no_viewer", f"cannot show job {job_id}: {message}") from None
    return JSONResponse({"job_id": job_id, "url": url, "live": False})


@jobs.get("/{job_id}/summary", responses=_RESULT_ERRORS)
def job_summary(job_id: str, ctx: Ctx) -> FileResponse:
    """summary.json: counts, fps, stage timings; ATE/RPE/drift when there is ground truth.
    SfM jobs: `status`, `complete`, `registered_images`, `total_images`, `unregistered_images`
    (with reasons), `mean_reprojection_error_px`, cameras, timings."""
    return FileResponse(_result(ctx, job_id, "summary.json"), media_type="application/json")


@jobs.get("/{job_id}/results.zip", response_class=FileResponse, responses=_RESULT_ERRORS)
def job_results(job_id: str, ctx: Ctx) -> FileResponse:
    """Everything `vslam run` writes (plus the EuRoC trajectory), zipped; for SfM jobs what
    `vslam sfm` writes, including the COLMAP model in `sparse/0/`."""
    path = _result(ctx, job_id, RESULTS_ZIP)
    return FileResponse(path, media_type="application/zip", filename=f"{job_id}_results.zip")


# ---------------------------------------------------------------------------- sessions
sessions = APIRouter(
    prefix="/v1/sessions", tags=["sessions"], dependencies=[Depends(require_token)]
)


def _session_or_404(ctx: ServiceContext, session_id: str):  # noqa: ANN202
    session = ctx.sessions.get(session_id)
    if session is None:
        raise ApiError(404, "not_found", f"no session {session_id!r}")
    return session


@sessions.post(
    "",
    status_code=201,
    response_model=SessionOut,
    responses={
        **ERRORS,
        422: {"model": ErrorBody, "description": "Bad calibration or options."},
        429: {"model": ErrorBody, "description": "Too many live sessions."},
    },
)
async def create_session(body: SessionCreate, ctx: Ctx) -> JSONResponse:
    """Start a live session for a stereo calibration; then stream frames to its WebSocket."""
    from vslam.io import SequenceError

    try:
        body.calibration.camera()
        await asyncio.to_thread(pipeline_config, body.model_dump(), body.preset or "default")
    except (SequenceError, ValueError, KeyError) as exc:
        raise ApiError(422, "bad_calibration", str(exc)) from None
    try:
        session = await ctx.sessions.create(body)
    except TooManySessions as exc:
        raise ApiError(429, "too_many_sessions", str(exc)) from None
    except SessionError as exc:
        raise ApiError(503, "session_failed", str(exc)) from None
    return JSONResponse(
        session.info(), status_code=201, headers={"Location": f"/v1/sessions/{session.id}"}
    )


@sessions.get("", response_model=list[SessionOut], responses=ERRORS)
async def list_sessions(ctx: Ctx) -> list[dict[str, Any]]:
    return [s.info() for s in ctx.sessions.all()]


@sessions.get("/{session_id}", response_model=SessionOut, responses=ERRORS)
async def get_session(session_id: str, ctx: Ctx) -> dict[str, Any]:
    """Counters (received, processed, dropped), last pose and status of a session."""
    return _session_or_404(ctx, session_id).info()


async def _snapshot(ctx: ServiceContext, session_id: str, what: str) -> bytes:
    session = _session_or_404(ctx, session_id)
    if session.state not in ("ready", "streaming"):
        raise ApiError(409, "session_ended", f"session {session_id} is {session.state}")
    try:
        return await session.snapshot(what)
    except SessionError as exc:
        raise ApiError(409, "session_failed", str(exc)) from None


@sessions.get(
    "/{session_id}/trajectory",
    responses={**ERRORS, 200: {"content": {"text/plain": {}}}},
    response_class=Response,
)
async def session_trajectory(
    session_id: str,
    ctx: Ctx,
    format: Literal["tum", "kitti", "euroc"] = "tum",  # noqa: A002
) -> Response:
    """The session's trajectory so far (every processed frame, latest estimates)."""
    data = await _snapshot(ctx, session_id, format)
    return Response(data, media_type="text/csv" if format == "euroc" else "text/plain")


@sessions.get("/{session_id}/map.ply", response_class=Response, responses=ERRORS)
async def session_map(session_id: str, ctx: Ctx) -> Response:
    """The session's landmark map so far, as a binary PLY."""
    data = await _snapshot(ctx, session_id, "map")
    return Response(data, media_type="application/octet-stream")


@sessions.delete("/{session_id}", status_code=204, responses=ERRORS)
async def delete_session(session_id: str, ctx: Ctx) -> Response:
    """End the session (its stream is closed, its pipeline stopped)."""
    if not await ctx.sessions.close(session_id):
        raise ApiError(404, "not_found", f"no session {session_id!r}")
    return Response(status_code=204)


# ---------------------------------------------------------------------------- WebSockets
streams = APIRouter()


async def _until_disconnect(websocket: WebSocket) -> None:
    with suppress(WebSocketDisconnect, RuntimeError):
        while (await websocket.receive())["type"] != "websocket.disconnect":
            pass


@streams.websocket("/v1/jobs/{job_id}/events")
async def job_events(websocket: WebSocket, job_id: str) -> None:
    """Job events: first `{"type": "state", "job": ...}` (the current record), then `progress`,
    `pose`, `keyframe`, `map`, `lost` and `state` events; closed after the terminal state.
    SfM jobs send `progress` (`stage`, `fraction`, `frames_total`) and `state` events only."""
    if not await authorize_websocket(websocket):
        return
    ctx: ServiceContext = websocket.app.state.ctx
    if not _ID.match(job_id) or await asyncio.to_thread(ctx.store.get, job_id) is None:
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


async def _stream_sender(websocket: WebSocket, out: asyncio.Queue) -> None:
    with suppress(WebSocketDisconnect, RuntimeError, OSError):
        while True:
            message = await out.get()
            if message is CLOSE:
                await websocket.close(1000, "session ended")
                return
            await websocket.send_text(json.dumps(message))


@streams.websocket("/v1/sessions/{session_id}/stream")
async def session_stream(websocket: WebSocket, session_id: str) -> None:
    """Live stream: binary stereo pairs in, `pose` / `dropped` / `error` / `map` JSON out."""
    if not await authorize_websocket(websocket):
        return
    ctx: ServiceContext = websocket.app.state.ctx
    session = ctx.sessions.get(session_id)
    if session is None:
        await deny(websocket, 404, f"no session {session_id!r}", "not_found")
        return
    if session.state not in ("ready", "streaming"):
        await deny(websocket, 409, f"session {session_id} is {session.state}", "session_ended")
        return
    if session.streaming:
        await deny(websocket, 409, "the session already has a stream", "already_streaming")
        return
    out = session.attach()
    sender: asyncio.Task | None = None
    try:
        await websocket.accept()
        cal = session.request.calibration
        await websocket.send_json(
            {
                "type": "hello",
                "session": session.id,
                "width": cal.width,
                "height": cal.height,
                "queue_size": ctx.settings.session_queue_size,
                "framing": "4-byte big-endian header length + JSON header "
                '{"timestamp", "left", "right"[, "frame"]} + left bytes + right bytes',
            }
        )
        sender = asyncio.create_task(_stream_sender(websocket, out))
        while True:
            receiver = asyncio.ensure_future(websocket.receive())
            done, _ = await asyncio.wait({receiver, sender}, return_when=asyncio.FIRST_COMPLETED)
            if sender in done:
                receiver.cancel()
                return
            message = receiver.result()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            if data is not None:
                try:
                    frame = parse_frame(data, session.frames_received)
                except FramingError as exc:
                    session.frames_received += 1
                    session.frames_failed += 1
                    session.report({"type": "error", "error": str(exc)})
                    continue
                session.submit(frame)
                continue
            try:
                control = json.loads(message.get("text") or "")
            except json.JSONDecodeError:
                control = None
            if isinstance(control, dict) and control.get("type") == "ping":
                session.report({"type": "pong"})
            elif isinstance(control, dict) and control.get("type") == "stats":
                session.report({"type": "stats", "session": session.info()})
            else:
                session.report(
                    {"type": "error", "error": "text messages must be {'type': 'ping'|'stats'}"}
                )
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass
    finally:
        session.detach(out)
        if sender is not None:
            sender.cancel()


# ---------------------------------------------------------------------------- app
def _errors_text(exc: ValidationError | RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    return "; ".join(parts)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service as an ASGI app. Worker processes start with the app's lifespan."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        settings.jobs_dir.mkdir(parents=True, exist_ok=True)
        remove_tree(settings.uploads_dir)  # partial uploads of a previous run
        settings.uploads_dir.mkdir(parents=True, exist_ok=True)
        store = JobStore(settings.db_path)
        hub = EventHub()
        hub.bind(asyncio.get_running_loop())
        manager = JobManager(settings, store, hub)
        await asyncio.to_thread(manager.start)
        session_manager = SessionManager(settings)
        session_manager.start()
        app.state.ctx = ServiceContext(
            settings=settings,
            store=store,
            hub=hub,
            jobs=manager,
            sessions=session_manager,
            validation=asyncio.Semaphore(max(1, min(4, settings.workers))),
            viewers=ViewerRegistry(settings.viewer_host, settings.max_viewers),
        )
        log.info(
            "vslam service: data %s, %d worker(s), auth %s",
            settings.data_dir,
            settings.workers,
            "on" if settings.token else "off",
        )
        try:
            yield
        finally:
            await asyncio.to_thread(app.state.ctx.viewers.close_all)
            await session_manager.close_all()
            await asyncio.to_thread(manager.stop)
            store.close()

    from vslam import __version__

    app = FastAPI(
        title="vslam",
        version=__version__,
        summary="Stereo visual SLAM as a service: batch jobs and live sessions.",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    app.state.settings = settings

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse({"detail": exc.message, "code": exc.code}, status_code=exc.status)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _STATUS_CODES.get(exc.status_code, "error")
        return JSONResponse(
            {"detail": exc.detail, "code": code},
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(
            {
                "detail": _errors_text(exc),
                "code": "invalid_request",
                "errors": jsonable_encoder(exc.errors()),
            },
            status_code=422,
        )

    @app.get("/healthz", tags=["service"])
    async def healthz(request: Request) -> dict[str, Any]:
        """Liveness (never needs the token)."""
        ctx: ServiceContext | None = getattr(request.app.state, "ctx", None)
        return {
            "status": "ok",
            "version": __version__,
            "workers_alive": ctx.jobs.workers_alive() if ctx else 0,
        }

    @app.get("/openapi.json", include_in_schema=False, dependencies=[Depends(require_token)])
    async def openapi() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False, dependencies=[Depends(require_token)])
    async def docs(request: Request) -> Response:
        token = request.query_params.get("token")
        url = "/openapi.json" + (f"?token={quote(token, safe='')}" if token else "")
        return get_swagger_ui_html(openapi_url=url, title="vslam API")

    app.include_router(jobs)
    app.include_router(sessions)
    app.include_router(streams)
    return app
