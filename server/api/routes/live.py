"""``/live`` (WebSocket): decimated tick records and events of the station's session, as they
happen; ``GET /live/schema``: the JSON Schemas of its messages (docs/live-stream.md).

Authentication, checked without the database (``server.api.deps.authenticate_token``): the
bearer token as the ``token`` query parameter, as an ``Authorization: Bearer`` header, or as
the first message ``{"token": "..."}`` (browsers cannot set headers on a WebSocket), the first
of these present. A missing, malformed, invalid or expired token, or a deactivated user, closes
the socket with code 1008 and a short reason (never a protocol error). The messages are built
by :mod:`server.services.live` and modelled in :mod:`server.api.live_messages`; the client may
send anything after authenticating (ignored), and closing the socket ends the subscription.
"""

from __future__ import annotations

import asyncio
import contextlib
import json

from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status

from server.api.deps import TokenUser, authenticate_token
from server.api.live_messages import LiveStreamSchema, live_stream_schema
from server.security import AuthenticationError
from server.services.live import LivePublisher, Subscription

router = APIRouter(tags=["live"])

TOKEN_TIMEOUT_S = 10.0
"""How long a client may take to send its token as the first message."""

CLOSE_REASON_BYTES = 123
"""RFC 6455 §5.5: a close frame's payload is at most 125 bytes, 2 of them the code."""

LIVE_PATH = "/live"


class _ClientGone(Exception):
    """The client closed the socket before it authenticated."""


def close_reason(text: str) -> str:
    """``text`` cut to what a close frame can carry (whole UTF-8 characters)."""
    return text.encode("utf-8")[:CLOSE_REASON_BYTES].decode("utf-8", errors="ignore")


def _header_token(websocket: WebSocket) -> str | None:
    header = websocket.headers.get("authorization")
    if header is None:
        return None
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise AuthenticationError("malformed Authorization header: send 'Bearer <token>'")
    return token.strip()


async def _first_message_token(websocket: WebSocket) -> str:
    try:
        received = await asyncio.wait_for(websocket.receive(), timeout=TOKEN_TIMEOUT_S)
    except TimeoutError:
        raise AuthenticationError('send the token first, as {"token": "..."}') from None
    if received["type"] == "websocket.disconnect":
        raise _ClientGone
    try:
        message = json.loads(received.get("text") or "")
    except ValueError:
        message = None
    token = message.get("token") if isinstance(message, dict) else None
    if not isinstance(token, str):
        raise AuthenticationError('the first message must be the text {"token": "..."}')
    return token


async def _send(websocket: WebSocket, subscription: Subscription) -> None:
    while True:
        await websocket.send_text(await subscription.queue.get())


async def _receive_until_closed(websocket: WebSocket) -> None:
    with contextlib.suppress(WebSocketDisconnect):
        while True:
            await websocket.receive_text()


@router.get(f"{LIVE_PATH}/schema")
async def live_schema(_user: TokenUser) -> LiveStreamSchema:
    """The ``/api/v1/live`` WebSocket: how to authenticate, the JSON Schema of each message
    (``schema``, ``ticks``, ``events``, ``status``) and the close codes. The WebSocket sends
    the schema message first, then the last status, then, about every 0.1 s, the new ticks
    (every 3rd tick, ≈ 9.3 Hz), the new events and the status when it changed. A client that
    falls 64 messages behind loses its oldest ones (the recording loses nothing). Any role;
    the token is checked without the database, like the stream's."""
    return live_stream_schema(f"/api/v1{LIVE_PATH}")


@router.websocket(LIVE_PATH)
async def live(websocket: WebSocket, token: str | None = None) -> None:
    """Stream the station's ticks (every 3rd), events and status changes to this client."""
    await websocket.accept()
    try:
        token = token or _header_token(websocket) or await _first_message_token(websocket)
        # From the token and the user directory: a database that is away cannot stop it.
        authenticate_token(websocket.app.state, token)
    except AuthenticationError as error:
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION, reason=close_reason(str(error)))
        return
    except _ClientGone:
        return
    publisher: LivePublisher | None = websocket.app.state.live
    if publisher is None:
        await websocket.close(
            code=status.WS_1011_INTERNAL_ERROR, reason="no station devices on this server"
        )
        return
    subscription = publisher.subscribe(asyncio.get_running_loop())
    try:
        await websocket.send_text(publisher.schema)
        if publisher.status_text is not None:
            await websocket.send_text(publisher.status_text)
        sender = asyncio.ensure_future(_send(websocket, subscription))
        receiver = asyncio.ensure_future(_receive_until_closed(websocket))
        done, pending = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in done:
            task.exception()  # retrieved: a closed socket ends the subscription either way
    finally:
        publisher.unsubscribe(subscription)
