"""``GET /health``: the only endpoint without authentication (for monitoring)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response, status

from server.api.deps import EngineDep, RuntimeDep, SettingsDep
from server.api.schemas import HealthRead
from server.services.health import HealthReport, check_health
from server.station_startup import StartupState, StationStartup

router = APIRouter(tags=["health"])


@router.get(
    "/health",
    response_model=HealthRead,
    responses={
        status.HTTP_503_SERVICE_UNAVAILABLE: {
            "model": HealthRead,
            "description": "Degraded (the database is unreachable) or starting (the API or "
            "the station's devices are not ready yet): ``problems`` says which.",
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
    being stored; ``starting`` while the station's devices are being built), version, station
    id; 503 while the database is down or the station is starting (not ready for clients)."""
    startup: StationStartup | None = request.app.state.station_startup
    report = check_health(
        engine,
        settings,
        runtime,
        request.app.state.sessions.recording_problem,
        starting=startup is not None and startup.state is StartupState.STARTING,
    )
    if not report.database.reachable or report.status == "starting":
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return report
