"""FastAPI dependencies shared by the routers: the service context (settings, job store,
managers), the settings, the API-token check and the job / session a path names."""

from __future__ import annotations

import asyncio
import re
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request

from server.api.errors import ApiError
from server.auth import token_ok
from server.db import JobStore
from server.events import EventHub
from server.jobs import JobManager
from server.sessions import LiveSession, SessionManager
from server.settings import Settings
from server.uploads import Limits
from server.viewers import ViewerRegistry

JOB_ID = re.compile(r"^[0-9a-f]{32}$")


@dataclass
class ServiceContext:
    """What the routes work with; built by the app's lifespan, kept in `app.state.ctx`."""

    settings: Settings
    store: JobStore
    hub: EventHub
    jobs: JobManager
    sessions: SessionManager
    validation: asyncio.Semaphore  # uploads validated at once (each decodes every image)
    viewers: ViewerRegistry


def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


Ctx = Annotated[ServiceContext, Depends(get_ctx)]


def get_settings(ctx: Ctx) -> Settings:
    return ctx.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def require_token(request: Request, settings: SettingsDep) -> None:
    """401 unless the request carries the API token (when one is set)."""
    if not token_ok(settings.token, request.headers, request.query_params.get("token")):
        raise HTTPException(
            status_code=401,
            detail="missing or invalid API token (Authorization: Bearer <token>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


def upload_limits(settings: SettingsDep) -> Limits:
    """The hostile-input limits of an upload."""
    return Limits(
        max_upload_bytes=settings.max_upload_bytes,
        max_uncompressed_bytes=settings.max_uncompressed_bytes,
        max_files=settings.max_files,
        max_field_bytes=settings.max_options_bytes,
    )


def find_job(ctx: ServiceContext, job_id: str) -> dict[str, Any] | None:
    """The job record named `job_id` (None: no such job, or not a job id)."""
    return ctx.store.get(job_id) if JOB_ID.match(job_id) else None


def job_or_404(job_id: str, ctx: Ctx) -> dict[str, Any]:
    """The job record of the path's `job_id`; 404 when there is none."""
    job = find_job(ctx, job_id)
    if job is None:
        raise ApiError(404, "not_found", f"no job {job_id!r}")
    return job


Job = Annotated[dict[str, Any], Depends(job_or_404)]


async def session_or_404(session_id: str, ctx: Ctx) -> LiveSession:
    """The live session of the path's `session_id`; 404 when there is none."""
    session = ctx.sessions.get(session_id)
    if session is None:
        raise ApiError(404, "not_found", f"no session {session_id!r}")
    return session


Session = Annotated[LiveSession, Depends(session_or_404)]
