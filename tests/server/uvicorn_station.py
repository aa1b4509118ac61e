"""A station's app in a real uvicorn server on a free loopback port.

The API runs on its own thread and event loop, so requests (and WebSocket clients) really run
concurrently with the test, which drives the station's ticks itself (virtual clock) or lets
them run on the wall clock.
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from fastapi import FastAPI
from sqlalchemy.engine import URL

from server.api import create_app
from server.db import make_engine, make_session_factory, repository
from server.db.models import SessionState, StimulationSession
from server.runtime.runtime import ControlRuntime
from server.services.sessions import SessionService
from server.station_service import Station
from tests.server.api_settings import settings_for
from tests.server.http_api import HttpApi, create_users
from tests.server.loopback import served_on_loopback
from tests.server.station_api import USERS, Wiring

STATION = "loopback-station"


@dataclass
class LiveStation:
    """A station's app in a real uvicorn server, a client logged in, its running session."""

    app: FastAPI
    loop: asyncio.AbstractEventLoop
    api: HttpApi
    wiring: Wiring
    url: URL
    port: int
    session_id: int = 0

    @property
    def station(self) -> Station:
        return self.app.state.station

    @property
    def sessions(self) -> SessionService:
        return self.app.state.sessions

    @property
    def runtime(self) -> ControlRuntime:
        view = self.station.view
        assert view is not None
        return view.runtime

    def on_loop(self, coroutine: Coroutine[Any, Any, Any]) -> Any:
        """Run ``coroutine`` on the server's event loop and return its result."""
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout=10.0)

    def audit(self, action: str) -> list[dict[str, Any]]:
        """The audit entries of ``action`` in the database (own engine: fresh connections)."""
        engine = make_engine(self.url)
        try:
            with make_session_factory(engine)() as db:
                return [
                    {"actor": e.actor, "at": e.at, "target": e.target, "after": e.after}
                    for e in repository.list_audit(db)
                    if e.action == action
                ]
        finally:
            engine.dispose()

    def session_state(self) -> SessionState:
        engine = make_engine(self.url)
        try:
            with make_session_factory(engine)() as db:
                return db.get_one(StimulationSession, self.session_id).state
        finally:
            engine.dispose()


@contextmanager
def live_station(url: URL, data_dir: Path, *, virtual: bool = True) -> Iterator[LiveStation]:
    """The app of a station served by uvicorn on a free loopback port: on the virtual clock
    (the test runs the ticks), or ``virtual=False`` ticking on the wall clock by itself."""
    wiring = Wiring()
    settings = settings_for(data_dir, url).model_copy(update={"station_id": STATION})
    station = Station.from_config(STATION, virtual=virtual, wrap_devices=wiring.wrap)
    app = create_app(settings, station=station)
    with served_on_loopback(app) as served:
        create_users(app.state.session_factory)
        with httpx.Client(base_url=served.url, timeout=30.0) as http:
            api = HttpApi(http)
            api.log_in(USERS)
            yield LiveStation(app, served.loop, api, wiring, url, served.port)
