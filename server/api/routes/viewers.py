"""Browser viewers (viser) of jobs: the live viewer of a running SLAM job, served by its
worker, or a viewer of a finished job's results, started in the API process.

    GET    /v1/jobs/{id}/viewer
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from server import db
from server.api.deps import Caller, Ctx, Job, ServiceContext, authenticate, job_or_404
from server.api.errors import ERRORS, ApiError, busy, too_many
from server.api.routes.jobs import result_file
from server.jobs import LiveViewer
from server.models import ErrorBody
from server.uploads import relative_message
from server.viewers import ViewerLimit

router = APIRouter(prefix="/v1/jobs", tags=["viewers"], dependencies=[Depends(authenticate)])

LIVE_VIEWER_WAIT_S = 10.0
_VIEWER_ERRORS = {
    **ERRORS,
    409: {
        "model": ErrorBody,
        "description": "No viewer now: the job is queued, failed or canceled, or its live "
        "viewer is disabled, starting, unavailable or closing.",
    },
    429: too_many(
        "The server has `VSLAM_MAX_VIEWERS` job viewers open, none of the tenant's; a tenant "
        "beyond `VSLAM_MAX_VIEWERS_PER_TENANT` gives up its least recently used one instead."
    ),
}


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


def _live_answer(job_id: str, live: LiveViewer) -> JSONResponse:
    """The answer for a running job whose worker reported its live viewer."""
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
    raise ApiError(409, "viewer_starting", f"the live viewer of job {job_id} is starting; retry")


@router.get("/{job_id}/viewer", responses=_VIEWER_ERRORS)
async def job_viewer(job: Job, ctx: Ctx, caller: Caller) -> JSONResponse:
    """A browser viewer (viser) of the job: `{"job_id", "url", "live"}`.

    A running SLAM job: its live viewer (`live: true`), served by the worker running the job
    (on `VSLAM_VIEWER_HOST`, a free port) from the moment the job starts until it ends, then
    closed; turned off by `VSLAM_LIVE_VIEWER=false`. A succeeded job (`live: false`): one
    viewer of its results, started on first request in the API process and kept until the job
    is deleted or more than `VSLAM_MAX_VIEWERS` are open. SfM jobs show their registered
    cameras and points (no keyframes; arbitrary scale) once they have results; a failed SfM
    job with a partial model shows that model. 409 for a queued, failed or canceled job.
    """
    job_id = job["id"]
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
            return _live_answer(job_id, live)
        job = await asyncio.to_thread(job_or_404, job_id, ctx, caller)  # it ended meanwhile
    result_file(ctx, job, "trajectory_tum.txt")
    results = ctx.jobs.results_dir(job_id)
    try:
        url = await asyncio.to_thread(ctx.viewers.url_for, job_id, results, job["owner"])
    except ViewerLimit as exc:
        raise busy("too_many_viewers", str(exc)) from None
    except (FileNotFoundError, ValueError) as exc:
        message = relative_message(str(exc), results)
        raise ApiError(409, "no_viewer", f"cannot show job {job_id}: {message}") from None
    return JSONResponse({"job_id": job_id, "url": url, "live": False})
