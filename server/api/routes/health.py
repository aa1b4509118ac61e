"""``GET /health``: the only endpoint without authentication (for monitoring)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response, status

from server.api.deps import EngineDep, RuntimeDep, SettingsDep
from server.api.schemas import HealthRead
from server.services.health import HealthReport, check_health

router = APIRouter(tags=["health"])


@router.get(
    "/health",
    response_model=HealthRead,
    responses={
        status.HTTP_503_SERVICE_UNAVAILABLE: {
            "model": HealthRead,
            "description": "Degraded: the database is unreachable (``problems`` says so).",
        }
    },
)
def read_health(
    engine: EngineDep,
    settings: SettingsDep,
    runtime: RuntimeDep,
    request: Request,
    response: Response,
) -> HealthReport:
    """Status (``degraded`` with its ``problems``: the database is down, or the session is not
    being stored), version, station id; 503 while the database is down."""
    report = check_health(engine, settings, runtime, request.app.state.sessions.recording_problem)
    if not report.database.reachable:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return report
