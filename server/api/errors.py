"""Error bodies of the API: every error is `{"detail": str, "code": str}` (a 422 from request
validation adds `errors`, pydantic's list), whatever raised it."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from server.models import ErrorBody

STATUS_CODES = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    422: "invalid_request",
    429: "too_many",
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
    """pydantic's errors as one line: `field.path: message; ...` (the `body` prefix dropped)."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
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


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    return JSONResponse(
        {
            "detail": errors_text(exc),
            "code": "invalid_request",
            "errors": jsonable_encoder(exc.errors()),
        },
        status_code=422,
    )


def install_error_handlers(app: FastAPI) -> None:
    """Answer `ApiError`, HTTP exceptions and request-validation errors with the error body."""
    app.add_exception_handler(ApiError, _api_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
