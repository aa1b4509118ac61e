"""The FastAPI application: ``create_app(settings)``.

The lifespan owns every resource: it migrates the database (Alembic is the only thing that makes
tables), opens the engine, marks the sessions this station left open as interrupted, and
disposes of the engine on shutdown. The control runtime, once it exists, is handed in and
reached through ``app.state.runtime`` (see ``server.services.health.RuntimeStatus``).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from server.api.deps import API_V1_PREFIX
from server.api.errors import register_exception_handlers
from server.api.routes import api_router
from server.db import make_engine, make_session_factory, migrate
from server.db.repository import interrupt_open_sessions
from server.services.health import RuntimeStatus, package_version
from server.settings import Settings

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


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    # Blocking database work runs off the event loop, like every sync endpoint.
    await run_in_threadpool(_open_database, app, app.state.settings)
    try:
        yield
    finally:
        app.state.engine.dispose()


def create_app(settings: Settings, *, runtime: RuntimeStatus | None = None) -> FastAPI:
    """The station's REST API under ``/api/v1`` (OpenAPI at ``/openapi.json``)."""
    app = FastAPI(
        title="FES Station",
        summary="Clinician control station for closed-loop functional electrical stimulation",
        version=package_version(),
        openapi_url="/openapi.json",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.state.runtime = runtime
    register_exception_handlers(app)
    app.include_router(api_router, prefix=API_V1_PREFIX)
    return app
