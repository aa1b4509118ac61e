"""Bounded requests: no request body grows the server's memory or work beyond a stated limit.

:class:`BoundedRequests` (ASGI middleware, outermost but for Starlette's error middleware)
reads every HTTP request body before the app sees it, counting the bytes as they arrive, so a
chunked body without ``Content-Length`` is held to the same limit as one that declares its
length (a declared length above the limit is refused before anything is read). Past the limit
it stops reading and answers 413 with the limit in bytes, in the API's error body
(``{"detail": "..."}``), and closes the connection (the rest of the body is never read). A
JSON body (or one without a content type, which FastAPI reads as JSON) must then also nest at
most :data:`MAX_BODY_DEPTH` levels and hold at most :data:`MAX_JSON_ITEMS` items in any array or
object, else it is a 422 naming the limit, measured before it is parsed
(:mod:`server.api.json_shape`), so that no document reaches the recursive parser or the
validators it would exhaust. Then the app reads the body from memory as if it had arrived.

The limits are settings (:class:`~server.settings.Settings`): ``max_body_bytes`` for every route,
``max_upload_bytes`` for the uploads (a reference profile's CSV table).
"""

from __future__ import annotations

from collections.abc import Mapping

from fastapi import FastAPI, status
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api.deps import API_V1_PREFIX
from server.api.errors import validation_response
from server.api.json_shape import measure_json
from server.services.validation import MAX_JSON_DEPTH
from server.settings import Settings

MAX_BODY_DEPTH = 2 * MAX_JSON_DEPTH
"""Levels a request body may nest: a stored document's :data:`MAX_JSON_DEPTH` inside a body's
own few, and far from the parser's recursion limit (1000)."""

MAX_JSON_ITEMS = 100_000
"""Items in any one array or object of a request body: twice the samples of the longest
reference profile (30 min at Ta = 36 ms), few enough that a loop over one stays quick."""

UPLOAD_ROUTES = (f"{API_V1_PREFIX}/reference-profiles",)
"""The routes held to ``max_upload_bytes`` instead (a CSV table inside the JSON body)."""

_INLINE_MEASURE_BYTES = 64 * 1024
"""Bodies longer than this are measured on a worker thread, not on the event loop (which also
serves the emergency stop)."""


class BodyTooLarge(Exception):
    """The body has more bytes than ``limit``."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"the request body is larger than the limit of {limit} bytes")
        self.limit = limit


class BoundedRequests:
    """The ASGI middleware (module docstring); ``limits``: a route's own byte limit by path."""

    def __init__(self, app: ASGIApp, *, max_body_bytes: int, limits: Mapping[str, int]) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.limits = dict(limits)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":  # the lifespan; a WebSocket's messages are uvicorn's to cap
            await self.app(scope, receive, send)
            return
        limit = self.limits.get(scope["path"], self.max_body_bytes)
        headers = Headers(scope=scope)
        try:
            body = await _read_body(receive, limit, headers.get("content-length"))
        except BodyTooLarge as error:
            response = JSONResponse(
                {"detail": str(error)},
                status_code=status.HTTP_413_CONTENT_TOO_LARGE,
                headers={"Connection": "close"},
            )
            await response(scope, receive, send)
            return
        if body is None:
            return  # the client went away: nobody to answer
        if body and _is_json(headers.get("content-type")):
            problem = await _shape_problem(body)
            if problem is not None:
                await validation_response([problem])(scope, receive, send)
                return
        await self.app(scope, _replay(body, receive), send)


def add_request_limits(app: FastAPI, settings: Settings) -> None:
    """Install :class:`BoundedRequests` on ``app`` with the limits of ``settings``."""
    app.add_middleware(
        BoundedRequests,
        max_body_bytes=settings.max_body_bytes,
        limits=dict.fromkeys(UPLOAD_ROUTES, settings.max_upload_bytes),
    )


async def _read_body(receive: Receive, limit: int, declared: str | None) -> bytes | None:
    """The whole body, or None if the client disconnected first; :class:`BodyTooLarge` as soon
    as it is known to exceed ``limit`` (a declared length is checked, then every chunk counted:
    the declaration may be missing or lie)."""
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise BodyTooLarge(limit)
    chunks: list[bytes] = []
    size = 0
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunk: bytes = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            raise BodyTooLarge(limit)
        chunks.append(chunk)
        if not message.get("more_body", False):
            return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that hands the app the body read already, then waits for the client as
    the original does (a response that streams listens for the disconnect)."""
    pending = [{"type": "http.request", "body": body, "more_body": False}]

    async def replayed() -> Message:
        return pending.pop() if pending else await receive()

    return replayed


def _is_json(content_type: str | None) -> bool:
    if content_type is None:
        return True
    media_type = content_type.partition(";")[0].strip().lower()
    return media_type == "application/json" or (
        media_type.startswith("application/") and media_type.endswith("+json")
    )


async def _shape_problem(body: bytes) -> dict[str, object] | None:
    """The 422 error of a body beyond the JSON limits, or None."""
    if len(body) <= _INLINE_MEASURE_BYTES:
        shape = measure_json(body)
    else:
        shape = await run_in_threadpool(measure_json, body)
    if shape.depth > MAX_BODY_DEPTH:
        return {
            "type": "json_too_deep",
            "loc": ["body"],
            "msg": f"JSON nested {shape.depth} levels deep; the limit is {MAX_BODY_DEPTH}",
        }
    if shape.longest > MAX_JSON_ITEMS:
        return {
            "type": "json_too_long",
            "loc": ["body"],
            "msg": f"a JSON array or object holds {shape.longest} items; "
            f"the limit is {MAX_JSON_ITEMS}",
        }
    return None
