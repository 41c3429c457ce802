"""Error bodies of the API: every error is `{"detail": str, "code": str}` (a 422 from request
validation adds `errors`, pydantic's list), whatever raised it."""

from __future__ import annotations

import logging
import math
import sqlite3
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from server.models import ErrorBody
from server.resources import disk_full_message

log = logging.getLogger(__name__)

STATUS_CODES = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    422: "invalid_request",
    429: "too_many",
    503: "unavailable",
    507: "disk_full",
}


class InvalidRequestBody(ErrorBody):
    """The body of a 422: request validation adds pydantic's `errors`."""

    errors: list[dict[str, Any]] | None = Field(
        None,
        description="Request validation: one entry per problem (`type`, `loc`, `msg`, "
        "`input`), as pydantic reports it. Absent when the content was refused.",
    )


#: Responses every authenticated route can give (OpenAPI `responses=`); FastAPI then leaves
#: out its own 422 (`HTTPValidationError`), which is not what the server sends.
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "Missing or invalid API token."},
    404: {"model": ErrorBody, "description": "No such job or session."},
    422: {"model": InvalidRequestBody, "description": "Invalid parameters."},
}


def invalid(description: str) -> dict[str, Any]:
    """The OpenAPI response of a 422 with its own `description`."""
    return {"model": InvalidRequestBody, "description": description}


#: Seconds a client refused for a full queue or too many sessions is told to wait.
RETRY_AFTER_S = 30


def too_many(description: str) -> dict[str, Any]:
    """The OpenAPI response of a 429 (it carries `Retry-After`)."""
    return {
        "model": ErrorBody,
        "description": description,
        "headers": {
            "Retry-After": {"description": "Seconds to wait.", "schema": {"type": "integer"}}
        },
    }


class ApiError(Exception):
    """An error answered as `{"detail": message, "code": code}` with `status` (and `headers`)."""

    def __init__(
        self, status: int, code: str, message: str, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message
        self.headers = headers


def busy(code: str, message: str) -> ApiError:
    """A 429 with `Retry-After`."""
    return ApiError(429, code, message, headers={"Retry-After": str(RETRY_AFTER_S)})


def errors_text(exc: ValidationError | RequestValidationError) -> str:
    """pydantic's errors as one line: `field.path: message; ...` (the `body` prefix dropped;
    at most `MAX_ERRORS` of them, each message cut to 400 characters)."""
    parts = []
    for err in safe_errors(exc):
        loc = ".".join(str(p) for p in err["loc"] if p != "body")
        parts.append(f"{loc}: {err['msg']}" if loc else err["msg"])
    return "; ".join(parts)


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    return JSONResponse(
        {"detail": exc.message, "code": exc.code}, status_code=exc.status, headers=exc.headers
    )


def allowed_methods(request: Request) -> list[str]:
    """The methods some route of the app serves at the request's path (one route is
    registered per method, so the one that answered 405 knows only its own)."""
    routes = request.app.router.routes
    allowed = []
    for method in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE"):
        probe = {**request.scope, "method": method}
        if any(route.matches(probe)[0] == Match.FULL for route in routes):
            allowed.append(method)
    return allowed


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = STATUS_CODES.get(exc.status_code, "error")
    headers = dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 405:
        headers["Allow"] = ", ".join(allowed_methods(request))
    return JSONResponse(
        {"detail": exc.detail, "code": code}, status_code=exc.status_code, headers=headers
    )


#: Characters of a client's input an error body quotes at most.
MAX_QUOTED = 200
#: Validation errors an error body lists at most.
MAX_ERRORS = 20


def quote(value: Any, limit: int = MAX_QUOTED) -> str:
    """`repr(value)`, cut to `limit` characters (an error body never echoes a large input)."""
    try:
        text = repr(value)
    except (RecursionError, ValueError):  # deeply nested input, a 5,000-digit integer
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _echo(value: Any) -> Any:
    """A validation error's `input` as it can be echoed: small finite JSON scalars as they
    are, anything else (NaN, Infinity, containers, long strings) as a short repr."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, int) and abs(value) < 2**53:
        return value
    if isinstance(value, float) and math.isfinite(value):
        return value
    if isinstance(value, str) and len(value) <= MAX_QUOTED:
        return value
    return quote(value)


def safe_errors(exc: ValidationError | RequestValidationError) -> list[dict[str, Any]]:
    """pydantic's errors, JSON-encodable and bounded: `type`, `loc`, `msg` and a short `input`
    (pydantic's `ctx` and `url` are left out: they can hold the exception or the input)."""
    out = []
    for err in exc.errors()[:MAX_ERRORS]:
        out.append(
            {
                "type": str(err.get("type", "")),
                "loc": [
                    p if isinstance(p, int) else str(p)[:MAX_QUOTED] for p in err.get("loc", ())
                ],
                "msg": str(err.get("msg", ""))[: 2 * MAX_QUOTED],
                "input": _echo(err.get("input")),
            }
        )
    return out


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = safe_errors(exc)
    return JSONResponse(
        {
            "detail": errors_text(exc),
            "code": "invalid_request",
            "errors": errors,
        },
        status_code=422,
    )


async def _store_error(request: Request, exc: sqlite3.Error) -> JSONResponse:
    """The job store could not be read or written: the server's fault, 507 when its disk is
    full, else 503 (logged; the client is told no more than that)."""
    log.error("%s %s: the job store failed: %s", request.method, request.url.path, exc)
    if disk_full_message(exc):
        return JSONResponse(
            {"detail": "the server's disk is full; try again later", "code": "disk_full"},
            status_code=507,
        )
    return JSONResponse(
        {"detail": "the job store is not available now; try again later", "code": "store_error"},
        status_code=503,
        headers={"Retry-After": str(RETRY_AFTER_S)},
    )


async def _os_error(request: Request, exc: OSError) -> JSONResponse:
    """A full disk met while answering (an upload's staging folder, a start map's copy): 507.
    Any other OSError is not a client's fault we know of: it stays a 500, with its trace."""
    if not disk_full_message(exc):
        raise exc
    log.error("%s %s: %s", request.method, request.url.path, exc)
    return JSONResponse(
        {"detail": "the server's disk is full; try again later", "code": "disk_full"},
        status_code=507,
    )


def install_error_handlers(app: FastAPI) -> None:
    """Answer `ApiError`, HTTP exceptions and request-validation errors with the error body,
    and the server's own resource failures (a full disk, the job store) with a 507 or 503."""
    app.add_exception_handler(sqlite3.Error, _store_error)  # type: ignore[arg-type]
    app.add_exception_handler(OSError, _os_error)  # type: ignore[arg-type]
    app.add_exception_handler(ApiError, _api_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
