"""Authentication of requests: the API key presented maps to a `Principal` (tenant, role).

HTTP routes and WebSockets accept the key as `Authorization: Bearer <key>` or as a
`?token=<key>` query parameter (browsers cannot set headers on a WebSocket or a download
link). Keys are looked up by their SHA-256, compared in constant time (`server.keys`).
Authentication is on as soon as one key is configured; `/healthz` is always open.
"""

from __future__ import annotations

import logging

from fastapi.responses import JSONResponse
from starlette.websockets import WebSocket

from server.keys import Keyring, Principal

log = logging.getLogger(__name__)

UNAUTHORIZED = "missing or invalid API key (Authorization: Bearer <key>)"


def presented_key(headers: dict | object, query_token: str | None) -> str | None:
    """The key a request carries: its bearer token, else its `?token=` parameter."""
    auth = headers.get("authorization")  # type: ignore[attr-defined]
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    return query_token or None


def principal_of(
    keyring: Keyring, headers: dict | object, query_token: str | None
) -> Principal | None:
    """The caller's `Principal`, or None when the key is missing or unknown."""
    return keyring.authenticate(presented_key(headers, query_token))


async def deny(websocket: WebSocket, status: int, detail: str, code: str) -> None:
    """Refuse a WebSocket handshake with an HTTP status (falls back to close code 1008)."""
    try:
        await websocket.send_denial_response(
            JSONResponse({"detail": detail, "code": code}, status_code=status)
        )
    except RuntimeError:  # server without the denial-response extension
        await websocket.close(code=1008, reason=detail[:120])


async def authorize_websocket(websocket: WebSocket) -> Principal | None:
    """The principal of the handshake's key; otherwise refuses it with 401 and returns None."""
    keyring = websocket.app.state.ctx.keyring
    principal = principal_of(keyring, websocket.headers, websocket.query_params.get("token"))
    if principal is None:
        await deny(websocket, 401, UNAUTHORIZED, "unauthorized")
    return principal
