"""The FastAPI application: ``create_app(settings)``.

The lifespan owns every resource: it migrates the database (Alembic is the only thing that makes
tables), opens the engine, marks the sessions this station left open as interrupted, and
disposes of the engine on shutdown. It loads the user directory (the roles token-only
authentication reads, ``server.services.user_directory``) and keeps it fresh while it runs.
A :class:`~server.station_service.Station` (the devices
and the session runtime) may be handed in: the lifespan then starts the session service and
the live publisher on it, and on shutdown ends the running session (stimulation off, recording
flushed) and closes the station. Without one the API serves the database only (sessions can
be read and exported, not run). A :class:`~server.station_startup.StationStartup` may be handed
in instead (``fes-station serve``): the API then answers while the station is being built, the
health check says ``starting`` and sessions are refused until the station is attached, once
ready (:mod:`server.station_startup`). The health check reads ``app.state.runtime``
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
from server.api.live_messages import LIVE_STREAM_DESCRIPTION
from server.api.request_limits import add_request_limits
from server.api.routes import api_router
from server.db import make_engine, make_session_factory, migrate
from server.db.repository import interrupt_open_sessions
from server.services.health import RuntimeStatus, package_version
from server.services.live import LivePublisher
from server.services.login_throttle import LoginThrottle, ThrottlePolicy
from server.services.sessions import SessionService
from server.services.user_directory import UserDirectory
from server.settings import Settings
from server.station_service import Station
from server.station_startup import StationStartup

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


def _attach_station(app: FastAPI, station: Station) -> None:
    """Run sessions and the live stream on ``station``, built after the API started."""
    app.state.station = station
    app.state.runtime = station
    app.state.live = LivePublisher(
        station, recording_problem=app.state.sessions.recording_problem
    ).start()
    app.state.sessions.attach_station(station)


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    # Blocking database work runs off the event loop, like every sync endpoint.
    settings: Settings = app.state.settings
    station: Station | None = app.state.station
    startup: StationStartup | None = app.state.station_startup
    await run_in_threadpool(_open_database, app, settings)
    app.state.sessions = SessionService(
        app.state.session_factory,
        settings.station_id,
        station,
        station_starting=startup is not None,
        recording_grace_s=settings.recording_grace_s,
    )
    app.state.live = (
        None
        if station is None
        else LivePublisher(station, recording_problem=app.state.sessions.recording_problem).start()
    )
    app.state.users.start()
    if startup is not None:
        startup.when_ready(lambda ready: _attach_station(app, ready))
    try:
        yield
    finally:
        try:
            if startup is not None:  # attaches nothing any more
                startup.shut_down("the station server shut down")
            app.state.users.stop()
            if app.state.live is not None:
                app.state.live.stop()
            # Stimulation off, the recording and the audit outbox flushed before the database
            # goes away.
            await run_in_threadpool(app.state.sessions.close, "the station server shut down")
            if startup is not None:
                startup.close("the station server shut down")
            elif station is not None:
                station.close("the station server shut down")
        finally:
            app.state.engine.dispose()


def create_app(
    settings: Settings,
    *,
    runtime: RuntimeStatus | None = None,
    station: Station | None = None,
    station_startup: StationStartup | None = None,
) -> FastAPI:
    """The station's REST API under ``/api/v1`` (OpenAPI at ``/openapi.json``).

    ``station``: this server's devices, on which sessions run; the app owns it from now on
    (its lifespan closes it). ``station_startup``: instead of ``station``, the station being built
    once the API listens; the app attaches it when ready and owns it too.
    """
    app = FastAPI(
        title="FES Station",
        summary="Clinician control station for closed-loop functional electrical stimulation",
        description=LIVE_STREAM_DESCRIPTION,
        version=package_version(),
        openapi_url="/openapi.json",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.state.station = station
    app.state.station_startup = station_startup
    app.state.runtime = runtime if runtime is not None else station
    app.state.login_throttle = LoginThrottle(
        ThrottlePolicy(
            free_failures_per_user=settings.login_free_failures_per_user,
            free_failures_per_address=settings.login_free_failures_per_address,
            first_backoff_s=settings.login_first_backoff_s,
            max_backoff_s=settings.login_max_backoff_s,
            max_backoff_last_admin_s=settings.login_max_backoff_last_admin_s,
        )
    )
    register_exception_handlers(app)
    add_request_limits(app, settings)
    app.include_router(api_router, prefix=API_V1_PREFIX)
    document_errors(app)
    return app
