"""Liveness and the API documentation.

GET    /healthz                       (never needs the token)
GET    /docs, /openapi.json           (neither needs the token: they hold no data; Swagger's
                                      Authorize button takes the key for the calls it makes)
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import JSONResponse, Response

router = APIRouter()


@router.get("/healthz", tags=["service"])
async def healthz(request: Request) -> dict[str, Any]:
    """Liveness (never needs the token): `status` "ok", "degraded" (the job store cannot be
    written now: `job_store` says why; or the dispatcher's steps fail: `dispatcher` says why)
    or "failing" (the job dispatcher stopped: `dispatcher` says why)."""
    from vslam import __version__

    ctx = getattr(request.app.state, "ctx", None)
    broken = ctx.jobs.broken if ctx else None
    store_error = ctx.jobs.store_error if ctx else None
    step_error = ctx.jobs.step_error if ctx else None
    dispatcher = (
        f"stopped: {broken}" if broken else f"failing: {step_error}" if step_error else "running"
    )
    return {
        "status": "failing" if broken else "degraded" if store_error or step_error else "ok",
        "version": __version__,
        "workers_alive": ctx.jobs.workers_alive() if ctx else 0,
        "executor": ctx.settings.executor if ctx else None,
        "dispatcher": dispatcher,
        "job_store": store_error or "ok",
    }


@router.get("/openapi.json", include_in_schema=False)
async def openapi(request: Request) -> JSONResponse:
    """The OpenAPI document: routes and schemas only, no data, so it needs no key."""
    return JSONResponse(request.app.openapi())


@router.get("/docs", include_in_schema=False)
async def docs() -> Response:
    """Swagger UI: its Authorize button takes the API key (kept across reloads), which every
    "Try it out" call then sends as `Authorization: Bearer <key>`."""
    return get_swagger_ui_html(
        openapi_url="/openapi.json",
        title="vslam API",
        swagger_ui_parameters={"persistAuthorization": True},
    )
