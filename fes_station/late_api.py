"""The station's API, imported, built and started after uvicorn listens.

Importing the API (FastAPI, the request and response models, SQLAlchemy's ORM) and migrating
the database take a second or more on a small machine, so ``fes-station serve`` hands uvicorn a
:class:`LateApi` instead: it answers at once, and meanwhile builds the app on a thread of its
own and runs the app's lifespan (which migrates and opens the database). Until the app has
started, ``GET /api/v1/health`` answers 503 ``starting`` with the health check's usual body,
and every other request is refused with 503 (a WebSocket's handshake too) without touching the
database, which may not be migrated yet. From then on every request goes to the app, and its
lifespan ends when uvicorn's does. A build or lifespan start that fails is kept in
:attr:`LateApi.error` and reported to ``when_failed``, so serve can stop and say why.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Generic, NamedTuple, TypeVar

if TYPE_CHECKING:
    from starlette.types import ASGIApp, Message, Receive, Scope, Send

    from server.services.health import HealthReport

HEALTH_PATH = "/api/v1/health"
"""The app's health check (``server.api``'s prefix and route, which this module must not
import: that is what it defers)."""
API_STARTING_DETAIL = "the station's API is starting: its database is not open yet; retry shortly"
RETRY_AFTER_S = 1
"""What a refused client is told to wait before asking again (``Retry-After``)."""


AppT = TypeVar("AppT", bound="ASGIApp")


class _Answer(NamedTuple):
    """A 503 with a JSON body, and when to ask again."""

    body: bytes

    @classmethod
    def of(cls, body: object) -> _Answer:
        return cls(json.dumps(body).encode())

    async def send(self, send: Send, kind: str) -> None:
        """Send it as an ``http.response`` or a ``websocket.http.response`` (``kind``)."""
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(self.body)).encode()),
            (b"retry-after", str(RETRY_AFTER_S).encode()),
        ]
        await send({"type": f"{kind}.start", "status": 503, "headers": headers})
        await send({"type": f"{kind}.body", "body": self.body})


_REFUSAL = _Answer.of({"detail": API_STARTING_DETAIL})


class _AppLifespan:
    """An ASGI app's lifespan, driven from here: :meth:`startup` and :meth:`shutdown` return
    once the app has answered, and raise the app's own error if it failed."""

    def __init__(self, app: ASGIApp, state: dict[str, Any]) -> None:
        self._to_app: asyncio.Queue[Message] = asyncio.Queue()
        self._from_app: asyncio.Queue[Message] = asyncio.Queue()
        scope = {"type": "lifespan", "asgi": {"version": "3.0", "spec_version": "2.0"}}
        self._task: asyncio.Future[None] = asyncio.ensure_future(
            app({**scope, "state": state}, self._to_app.get, self._from_app.put)
        )

    async def startup(self) -> None:
        await self._step("lifespan.startup")

    async def shutdown(self) -> None:
        await self._step("lifespan.shutdown")
        await self._task

    async def _step(self, asked: str) -> None:
        await self._to_app.put({"type": asked})
        answer = asyncio.ensure_future(self._from_app.get())
        await asyncio.wait((answer, self._task), return_when=asyncio.FIRST_COMPLETED)
        if not answer.done():
            answer.cancel()
        if answer.done() and answer.result()["type"] == f"{asked}.complete":
            return
        # The app failed (and, as Starlette does, raises once it has said so) or ended.
        await asyncio.wait((self._task,))
        error = self._task.exception()
        raise error if error is not None else RuntimeError(f"the app did not complete {asked}")


class LateApi(Generic[AppT]):
    """An ASGI app that stands in for ``build()``'s app until that app has started.

    ``build`` runs on a thread of its own once uvicorn's lifespan starts, so uvicorn listens
    without waiting for it; ``starting_health`` is the health check's body meanwhile.
    ``when_started(app)`` runs on the event loop once the app's lifespan has started,
    ``when_failed`` with the error if the build or the lifespan's start failed. A lifespan
    shutdown before the app started waits for the build (and the app's start, if under way)
    to end, then shuts the app down: no start is left half-way, and an app not started yet is
    never started.
    """

    def __init__(
        self,
        build: Callable[[], AppT],
        starting_health: HealthReport,
        *,
        when_started: Callable[[AppT], None] = lambda _app: None,
        when_failed: Callable[[BaseException], None] = lambda _error: None,
    ) -> None:
        self._build = build
        self._health_answer = _Answer.of(dataclasses.asdict(starting_health))
        self._when_started = when_started
        self._when_failed = when_failed
        self._app: AppT | None = None
        self._lifespan: _AppLifespan | None = None
        self._start: asyncio.Task[None] | None = None
        self._stopping = False
        self.error: BaseException | None = None
        """Why the app did not start, else None."""

    @property
    def started(self) -> bool:
        """Whether requests go to the app now."""
        return self._app is not None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "lifespan":
            await self._run_lifespan(scope, receive, send)
        elif self._app is not None:
            await self._app(scope, receive, send)
        else:
            await self._refuse(scope, send)

    async def _run_lifespan(self, scope: Scope, receive: Receive, send: Send) -> None:
        await receive()  # lifespan.startup
        self._start = asyncio.create_task(self._start_app(scope.get("state", {})))
        await send({"type": "lifespan.startup.complete"})
        await receive()  # lifespan.shutdown
        self._stopping = True
        await self._start
        try:
            if self._lifespan is not None:
                await self._lifespan.shutdown()
        except Exception as error:
            await send({"type": "lifespan.shutdown.failed", "message": repr(error)})
            raise
        await send({"type": "lifespan.shutdown.complete"})

    async def _start_app(self, state: dict[str, Any]) -> None:
        try:
            app = await asyncio.to_thread(self._build)
            if self._stopping:  # asked to stop meanwhile: never started
                return
            self._lifespan = _AppLifespan(app, state)
            await self._lifespan.startup()
        except Exception as error:
            self._lifespan = None  # it ended with its failed start
            self.error = error
            self._when_failed(error)
            return
        if not self._stopping:  # else it is only shut down
            self._app = app
            self._when_started(app)

    async def _refuse(self, scope: Scope, send: Send) -> None:
        is_health = scope["type"] == "http" and scope["path"] == HEALTH_PATH
        answer = self._health_answer if is_health else _REFUSAL
        if scope["type"] == "http":
            await answer.send(send, "http.response")
        elif "websocket.http.response" in scope.get("extensions", {}):
            await answer.send(send, "websocket.http.response")
        else:  # the server cannot answer a handshake with a status: "try again later"
            await send({"type": "websocket.close", "code": 1013})
