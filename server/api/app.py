"""The FastAPI application: ``create_app(settings)``.

The lifespan owns every resource: it migrates the database (Alembic is the only thing that makes
tables), opens the engine, marks the sessions this station left open as interrupted, and
disposes of the engine on shutdown. It loads the user directory (the roles token-only
authentication reads, ``server.services.user_directory``) and keeps it fresh while it runs.
A :class:`~server.station_service.Station` (the devices
and the session runtime) may be handed in: the lifespan then starts the session service and
the live publisher on it, and on shutdown ends the running session (stimulation off, recording
flushed) and closes the station. Without one the API serves the database only (sessions can
be read and exported, not run). The health check reads ``app.state.runtime``
(``server.services.health.RuntimeStatus``): the station, unless another runtime is given.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from server.api.deps import API_V1_PREFIX
from server.api.documented_errors import document_errors
from server.api.errors import register_exception_handlers
from server.api.routes import api_router
from server.db import make_engine, make_session_factory, migrate
from server.db.repository import interrupt_open_sessions
from server.services.health import RuntimeStatus, package_version
from server.services.live import LivePublisher
from server.services.sessions import SessionService
from server.services.user_directory import UserDirectory
from server.settings import Settings
from server.station_service import Station

logger = logging.getLogger(__name__)


def _open_database(app: FastAPI, settings: Settings) -> None:
    """Migrate, open the engine and close what a previous run of this station left open."""
    migrate(settings.database_url)
    engine = make_engine(settings.database_url)
    session_factory = make_session_factory(engine)
    with session_factory.begin() as db:
        interrupted = interrupt_open_sessions(db, settings.station_id)
    for stim_session in interrupted:
        logger.warning(
            "session %d was open when station %s stopped; marked interrupted",
            stim_session.id,
            settings.station_id,
        )
    app.state.engine = engine
    app.state.session_factory = session_factory
    users = UserDirectory(session_factory)
    users.reload()
    app.state.users = users


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    # Blocking database work runs off the event loop, like every sync endpoint.
    settings: Settings = app.state.settings
    station: Station | None = app.state.station
    await run_in_threadpool(_open_database, app, settings)
    app.state.sessions = SessionService(
        app.state.session_factory,
        settings.station_id,
        station,
        recording_grace_s=settings.recording_grace_s,
    )
    app.state.live = (
        None
        if station is None
        else LivePublisher(station, recording_problem=app.state.sessions.recording_problem).start()
    )
    app.state.users.start()
    try:
        yield
    finally:
        try:
            app.state.users.stop()
            if app.state.live is not None:
                app.state.live.stop()
            # Stimulation off, the recording and the audit outbox flushed before the database
            # goes away.
            await run_in_threadpool(app.state.sessions.close, "the station server shut down")
            if station is not None:
                station.close("the station server shut down")
        finally:
            app.state.engine.dispose()


def create_app(
    settings: Settings,
    *,
    runtime: RuntimeStatus | None = None,
    station: Station | None = None,
) -> FastAPI:
    """The station's REST API under ``/api/v1`` (OpenAPI at ``/openapi.json``).

    ``station``: this server's devices, on which sessions run; the app owns it from now on
    (its lifespan closes it).
    """
    app = FastAPI(
        title="FES Station",
        summary="Clinician control station for closed-loop functional electrical stimulation",
        version=package_version(),
        openapi_url="/openapi.json",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.state.station = station
    app.state.runtime = runtime if runtime is not None else station
    register_exception_handlers(app)
    app.include_router(api_router, prefix=API_V1_PREFIX)
    document_errors(app)
    return app
