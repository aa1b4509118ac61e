"""``GET /health``: the only endpoint without authentication (for monitoring)."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.api.deps import EngineDep, RuntimeDep, SettingsDep
from server.api.schemas import HealthRead
from server.services.health import HealthReport, check_health

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthRead)
def read_health(
    engine: EngineDep, settings: SettingsDep, runtime: RuntimeDep, response: Response
) -> HealthReport:
    """Status, database reachability, version, station id; 503 while the database is down."""
    report = check_health(engine, settings, runtime)
    if not report.database.reachable:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return report
