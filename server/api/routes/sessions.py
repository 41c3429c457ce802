"""Live sessions: create, list, status, snapshots, delete and the frame stream WebSocket.

POST   /v1/sessions                   JSON SessionCreate
GET    /v1/sessions, /v1/sessions/{id}
GET    /v1/sessions/{id}/trajectory?format=tum|kitti|euroc, /v1/sessions/{id}/map.ply
DELETE /v1/sessions/{id}
WS     /v1/sessions/{id}/stream
"""

from __future__ import annotations

import asyncio
import json
from contextlib import suppress
from typing import Any, Literal

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response
from starlette.websockets import WebSocket, WebSocketDisconnect

from server.api.deps import Caller, Ctx, ServiceContext, Session, authenticate, find_session
from server.api.errors import ERRORS, ApiError, busy, invalid, too_many
from server.api.routes.jobs import TRAJECTORY_CONTENT
from server.auth import authorize_websocket, deny
from server.models import ErrorBody, SessionOut
from server.options import SessionCreate, pipeline_config
from server.sessions import (
    CLOSE,
    FramingError,
    LiveSession,
    SessionError,
    TooManySessions,
    parse_frame,
)

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], dependencies=[Depends(authenticate)])
#: WebSockets authenticate in their handler (a refused handshake is answered before `accept`).
streams = APIRouter(tags=["sessions"])


@router.post(
    "",
    status_code=201,
    response_model=SessionOut,
    responses={
        **ERRORS,
        400: {"model": ErrorBody, "description": "The body is not JSON."},
        422: invalid("Bad calibration or options."),
        429: too_many("Too many live sessions (`VSLAM_MAX_SESSIONS`)."),
    },
)
async def create_session(body: SessionCreate, ctx: Ctx, caller: Caller) -> JSONResponse:
    """Start a live session for a stereo calibration; then stream frames to its WebSocket."""
    from vslam.io import SequenceError

    try:
        body.calibration.camera()
        await asyncio.to_thread(pipeline_config, body.model_dump(), body.preset or "default")
    except (SequenceError, ValueError) as exc:  # ConfigError is a ValueError
        raise ApiError(422, "bad_calibration", str(exc)) from None
    try:
        session = await ctx.sessions.create(body, owner=caller.name)
    except TooManySessions as exc:
        raise busy("too_many_sessions", str(exc)) from None
    except SessionError as exc:
        raise ApiError(503, "session_failed", str(exc)) from None
    return JSONResponse(
        session.info(), status_code=201, headers={"Location": f"/v1/sessions/{session.id}"}
    )


@router.get("", response_model=list[SessionOut], responses=ERRORS)
async def list_sessions(ctx: Ctx, caller: Caller) -> list[dict[str, Any]]:
    """The caller's live sessions (an admin's: every tenant's), oldest first."""
    return [s.info() for s in ctx.sessions.all() if caller.owns(s.owner)]


@router.get("/{session_id}", response_model=SessionOut, responses=ERRORS)
async def get_session(session: Session) -> dict[str, Any]:
    """Counters (received, processed, dropped), last pose and status of a session."""
    return session.info()


_ENDED = {"model": ErrorBody, "description": "The session has ended or failed."}


async def _snapshot(session: LiveSession, what: str) -> bytes:
    if session.state not in ("ready", "streaming"):
        raise ApiError(409, "session_ended", f"session {session.id} is {session.state}")
    try:
        return await session.snapshot(what)
    except SessionError as exc:
        raise ApiError(409, "session_failed", str(exc)) from None


@router.get(
    "/{session_id}/trajectory",
    responses={**ERRORS, 409: _ENDED, 200: TRAJECTORY_CONTENT},
    response_class=Response,
)
async def session_trajectory(
    session: Session,
    format: Literal["tum", "kitti", "euroc"] = "tum",  # noqa: A002
) -> Response:
    """The session's trajectory so far (every processed frame, latest estimates)."""
    data = await _snapshot(session, format)
    return Response(data, media_type="text/csv" if format == "euroc" else "text/plain")


@router.get("/{session_id}/map.ply", response_class=Response, responses={**ERRORS, 409: _ENDED})
async def session_map(session: Session) -> Response:
    """The session's landmark map so far, as a binary PLY."""
    data = await _snapshot(session, "map")
    return Response(data, media_type="application/octet-stream")


@router.delete("/{session_id}", status_code=204, responses=ERRORS)
async def delete_session(session: Session, ctx: Ctx) -> Response:
    """End the session (its stream is closed, its pipeline stopped)."""
    if not await ctx.sessions.close(session.id):
        raise ApiError(404, "not_found", f"no session {session.id!r}")
    return Response(status_code=204)


async def _stream_sender(websocket: WebSocket, out: asyncio.Queue) -> None:
    with suppress(WebSocketDisconnect, RuntimeError, OSError):
        while True:
            message = await out.get()
            if message is CLOSE:
                await websocket.close(1000, "session ended")
                return
            await websocket.send_text(json.dumps(message))


def _control(session: LiveSession, text: str | None) -> None:
    """Answer a text message of the stream: `ping` and `stats`; anything else is an error."""
    try:
        control = json.loads(text or "")
    except (ValueError, RecursionError):  # not JSON, too deep, a 5,000-digit number
        control = None
    if isinstance(control, dict) and control.get("type") == "ping":
        session.report({"type": "pong"})
    elif isinstance(control, dict) and control.get("type") == "stats":
        session.report({"type": "stats", "session": session.info()})
    else:
        session.report({"type": "error", "error": "text messages must be {'type': 'ping'|'stats'}"})


@streams.websocket("/v1/sessions/{session_id}/stream")
async def session_stream(websocket: WebSocket, session_id: str) -> None:
    """Live stream: binary stereo pairs in, `pose` / `dropped` / `error` JSON out per frame, and
    `map`, `keyframe`, `lost`, `loop_closed`, `relocalized`, `relocalization_failed` and
    `moving_objects` events (the fields of the job events WebSocket) before the frame's
    `pose`."""
    caller = await authorize_websocket(websocket)
    if caller is None:
        return
    ctx: ServiceContext = websocket.app.state.ctx
    session = find_session(ctx, session_id, caller)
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
            if data is None:
                _control(session, message.get("text"))
                continue
            try:
                frame = parse_frame(data, session.frames_received)
            except FramingError as exc:
                session.frames_received += 1
                session.frames_failed += 1
                session.report({"type": "error", "error": str(exc)})
                continue
            session.submit(frame)
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass
    finally:
        session.detach(out)
        if sender is not None:
            sender.cancel()
