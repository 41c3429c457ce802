"""Bearer-token authentication (on when `VSLAM_API_TOKEN` is set).

HTTP routes and WebSockets accept the token as `Authorization: Bearer <token>` or as a
`?token=<token>` query parameter (browsers cannot set headers on a WebSocket or a download
link). Tokens are compared in constant time. `/healthz` is always open.
"""

from __future__ import annotations

import hmac
import logging

from fastapi.responses import JSONResponse
from starlette.websockets import WebSocket

log = logging.getLogger(__name__)


def _presented(headers: dict | object, query_token: str | None) -> str | None:
    auth = headers.get("authorization")  # type: ignore[attr-defined]
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    return query_token or None


def token_ok(expected: str | None, headers: dict | object, query_token: str | None) -> bool:
    if expected is None:
        return True
    given = _presented(headers, query_token)
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


async def deny(websocket: WebSocket, status: int, detail: str, code: str) -> None:
    """Refuse a WebSocket handshake with an HTTP status (falls back to close code 1008)."""
    try:
        await websocket.send_denial_response(
            JSONResponse({"detail": detail, "code": code}, status_code=status)
        )
    except RuntimeError:  # server without the denial-response extension
        await websocket.close(code=1008, reason=detail[:120])


async def authorize_websocket(websocket: WebSocket) -> bool:
    """True if the handshake carries the token; otherwise refuses it with 401 and returns False."""
    expected = websocket.app.state.ctx.settings.token
    if token_ok(expected, websocket.headers, websocket.query_params.get("token")):
        return True
    await deny(websocket, 401, "missing or invalid API token", "unauthorized")
    return False
