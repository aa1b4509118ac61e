"""The API started after uvicorn listens (``fes_station.late_api``): until the app has started,
the health check says ``starting`` with 503 and every other request is refused with 503, the
database untouched; then every request goes to the app. A failed start is kept and reported; a
stop before the app is built never starts it."""

from __future__ import annotations

import asyncio
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from sqlalchemy.engine import URL
from starlette.types import Message, Receive, Scope, Send
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from fes_station.late_api import API_STARTING_DETAIL, HEALTH_PATH, LateApi
from server.api import create_app
from server.api.schemas import HealthRead
from server.db import MigrationError
from server.services.health import (
    API_STARTING,
    DEVICES_STARTING,
    api_starting_report,
    package_version,
)
from server.settings import Settings
from server.station_service import Station
from server.station_startup import StationStartup
from tests.server.api_settings import settings_for
from tests.server.db_tables import table_names
from tests.server.loopback import served_on_loopback
from tests.waiting import held, wait_until

DEADLINE_S = 30.0


def _unbuilt_station() -> Station:
    raise AssertionError("these tests never start the station's build")


def _app_of(settings: Settings) -> Callable[[], FastAPI]:
    return lambda: create_app(settings, station_startup=StationStartup(_unbuilt_station))


def test_until_the_app_started_only_health_answers_and_the_database_is_untouched(
    sqlite_url: URL, tmp_path: Path
) -> None:
    settings = settings_for(tmp_path, sqlite_url)
    gate, build = held(_app_of(settings), DEADLINE_S)
    started: list[FastAPI] = []
    late = LateApi(build, api_starting_report(settings), when_started=started.append)
    with served_on_loopback(late) as served, httpx.Client(base_url=served.url) as http:
        health = http.get(HEALTH_PATH)
        assert health.status_code == 503
        assert health.headers["retry-after"] == "1"
        assert HealthRead.model_validate(health.json()).model_dump() == {
            "status": "starting",
            "database": {"reachable": False, "backend": "sqlite"},
            "version": package_version(),
            "station_id": settings.station_id,
            "problems": [API_STARTING, DEVICES_STARTING],
            "devices": None,
            "runtime_timing": None,
        }
        for method, path in (("GET", "/api/v1/sessions"), ("POST", "/api/v1/auth/token")):
            refused = http.request(method, path, data={"username": "a", "password": "b"})
            assert (refused.status_code, refused.json()) == (503, {"detail": API_STARTING_DETAIL})
        with pytest.raises(InvalidStatus) as handshake:
            connect(f"ws://127.0.0.1:{served.port}/api/v1/live", open_timeout=DEADLINE_S)
        assert handshake.value.response.status_code == 503
        assert (late.started, started, table_names(sqlite_url)) == (False, [], set())

        gate.set()
        wait_until(lambda: late.started, DEADLINE_S, what="the app to start")
        health = http.get(HEALTH_PATH)  # now the app's own health check: the database is open
        assert health.status_code == 503
        assert health.json()["database"] == {"reachable": True, "backend": "sqlite"}
        assert health.json()["problems"] == [DEVICES_STARTING]
        assert http.get("/api/v1/sessions").status_code == 401  # the app's own refusal
        assert len(started) == 1
        assert started[0].state.settings is settings
        assert {"alembic_version", "sessions", "users"} <= table_names(sqlite_url)
    assert late.error is None


def test_a_failed_migration_is_kept_and_reported_and_requests_stay_refused(
    sqlite_url: URL, tmp_path: Path
) -> None:
    # A database migrated by a newer FES Station: its revision is unknown here.
    with sqlite3.connect(str(sqlite_url.database)) as database:
        database.execute("CREATE TABLE alembic_version (version_num VARCHAR(32) PRIMARY KEY)")
        database.execute("INSERT INTO alembic_version VALUES ('deadbeef')")
    settings = settings_for(tmp_path, sqlite_url)
    failures: list[BaseException] = []
    started: list[FastAPI] = []
    late = LateApi(
        _app_of(settings),
        api_starting_report(settings),
        when_started=started.append,
        when_failed=failures.append,
    )
    with served_on_loopback(late) as served, httpx.Client(base_url=served.url) as http:
        wait_until(lambda: failures != [], DEADLINE_S, what="the failed start")
        assert failures == [late.error]
        assert isinstance(late.error, MigrationError)
        assert str(late.error) == (
            f"the database sqlite:///{sqlite_url.database} could not be migrated to head: "
            "CommandError: Can't locate revision identified by 'deadbeef'"
        )
        assert http.get(HEALTH_PATH).json()["problems"] == [API_STARTING, DEVICES_STARTING]
        assert http.get("/api/v1/sessions").status_code == 503
        assert (late.started, started) == (False, [])
    assert table_names(sqlite_url) == {"alembic_version"}  # nothing half-made


class _RecordingApp:
    """An ASGI app that records the lifespan messages it was sent."""

    def __init__(self) -> None:
        self.received: list[str] = []

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        assert scope["type"] == "lifespan"
        while True:
            message = await receive()
            self.received.append(message["type"])
            await send({"type": f"{message['type']}.complete"})
            if message["type"] == "lifespan.shutdown":
                return


class _Lifespan:
    """``late``'s lifespan, driven as uvicorn drives it."""

    def __init__(self, late: LateApi[Any]) -> None:
        self.to_late: asyncio.Queue[Message] = asyncio.Queue()
        self.answers: asyncio.Queue[Message] = asyncio.Queue()
        scope: Scope = {"type": "lifespan", "state": {}}
        self.task = asyncio.create_task(late(scope, self.to_late.get, self.answers.put))

    async def ask(self, message_type: str) -> None:
        await self.to_late.put({"type": message_type})
        while not self.to_late.empty():  # taken once the queue is empty
            await asyncio.sleep(0)


def test_a_stop_before_the_app_is_built_never_starts_it(sqlite_url: URL, tmp_path: Path) -> None:
    app = _RecordingApp()
    gate, build = held(lambda: app, DEADLINE_S)
    started: list[_RecordingApp] = []
    late = LateApi(
        build, api_starting_report(settings_for(tmp_path, sqlite_url)), when_started=started.append
    )

    async def scenario() -> list[Message]:
        lifespan = _Lifespan(late)
        await lifespan.ask("lifespan.startup")
        await lifespan.ask("lifespan.shutdown")
        gate.set()  # the build ends only after the shutdown was asked for
        await asyncio.wait_for(lifespan.task, DEADLINE_S)
        return [lifespan.answers.get_nowait() for _ in range(lifespan.answers.qsize())]

    assert asyncio.run(scenario()) == [
        {"type": "lifespan.startup.complete"},
        {"type": "lifespan.shutdown.complete"},
    ]
    assert (app.received, started, late.started, late.error) == ([], [], False, None)


def test_a_built_app_is_started_once_and_shut_down_with_the_server(
    sqlite_url: URL, tmp_path: Path
) -> None:
    app = _RecordingApp()
    started: list[_RecordingApp] = []

    async def scenario() -> list[Message]:
        ready = asyncio.Event()

        def when_started(built: _RecordingApp) -> None:
            started.append(built)
            ready.set()

        late = LateApi(
            lambda: app,
            api_starting_report(settings_for(tmp_path, sqlite_url)),
            when_started=when_started,
        )
        lifespan = _Lifespan(late)
        await lifespan.ask("lifespan.startup")
        await asyncio.wait_for(ready.wait(), DEADLINE_S)
        assert late.started
        await lifespan.ask("lifespan.shutdown")
        await asyncio.wait_for(lifespan.task, DEADLINE_S)
        return [lifespan.answers.get_nowait() for _ in range(lifespan.answers.qsize())]

    assert asyncio.run(scenario()) == [
        {"type": "lifespan.startup.complete"},
        {"type": "lifespan.shutdown.complete"},
    ]
    assert app.received == ["lifespan.startup", "lifespan.shutdown"]
    assert started == [app]
