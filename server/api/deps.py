"""FastAPI dependencies shared by the routers: the service context (settings, job store,
managers), the settings, the caller (`Principal`, from its API key) and the job / session a
path names. A job or session of another tenant is answered 404, like one that does not exist,
so a key cannot learn that another tenant's resource exists; an admin key sees them all."""

from __future__ import annotations

import asyncio
import re
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.api.errors import ApiError
from server.auth import UNAUTHORIZED, principal_of
from server.db import JobStore
from server.events import EventHub
from server.jobs import JobManager
from server.keys import Keyring, Principal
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
    keyring: Keyring


def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


Ctx = Annotated[ServiceContext, Depends(get_ctx)]


def get_settings(ctx: Ctx) -> Settings:
    return ctx.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


#: Declares the bearer key in the OpenAPI document, so /docs has an Authorize button; the key
#: itself is checked by `authenticate` (which also takes `?token=`).
BEARER = HTTPBearer(
    auto_error=False,
    scheme_name="apiKey",
    description="An API key (`vslam keys add NAME`, or the server's VSLAM_API_TOKEN) as "
    "`Authorization: Bearer <key>`.",
)


def authenticate(
    request: Request,
    ctx: Ctx,
    _bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)] = None,
) -> Principal:
    """The caller, from the API key the request carries; 401 when it carries no known key."""
    principal = principal_of(ctx.keyring, request.headers, request.query_params.get("token"))
    if principal is None:
        raise HTTPException(
            status_code=401, detail=UNAUTHORIZED, headers={"WWW-Authenticate": "Bearer"}
        )
    return principal


Caller = Annotated[Principal, Depends(authenticate)]


def upload_limits(settings: SettingsDep) -> Limits:
    """The hostile-input limits of an upload."""
    return Limits(
        max_upload_bytes=settings.max_upload_bytes,
        max_uncompressed_bytes=settings.max_uncompressed_bytes,
        max_files=settings.max_files,
        max_field_bytes=settings.max_options_bytes,
    )


def find_job(ctx: ServiceContext, job_id: str, caller: Principal) -> dict[str, Any] | None:
    """The job record named `job_id` if `caller` may see it (None: no such job, not a job
    id, or a job of another tenant)."""
    job = ctx.store.get(job_id) if JOB_ID.match(job_id) else None
    return job if job is not None and caller.owns(job["owner"]) else None


def job_or_404(job_id: str, ctx: Ctx, caller: Caller) -> dict[str, Any]:
    """The job record of the path's `job_id`; 404 when there is none (for this caller)."""
    job = find_job(ctx, job_id, caller)
    if job is None:
        raise ApiError(404, "not_found", f"no job {job_id!r}")
    return job


Job = Annotated[dict[str, Any], Depends(job_or_404)]


def find_session(ctx: ServiceContext, session_id: str, caller: Principal) -> LiveSession | None:
    """The live session `session_id` if `caller` may see it (None: none, or another tenant's)."""
    session = ctx.sessions.get(session_id)
    return session if session is not None and caller.owns(session.owner) else None


async def session_or_404(session_id: str, ctx: Ctx, caller: Caller) -> LiveSession:
    """The live session of the path's `session_id`; 404 when there is none (for this caller)."""
    session = find_session(ctx, session_id, caller)
    if session is None:
        raise ApiError(404, "not_found", f"no session {session_id!r}")
    return session


Session = Annotated[LiveSession, Depends(session_or_404)]
