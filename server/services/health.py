"""The station's health: database, version, recording, and (once attached) devices and timing.

``starting`` while the station's API and database are being opened and then while its devices
are being built (``fes-station serve`` answers before either is ready); ``degraded`` when the
database is unreachable or the current session is not being stored (``problems`` names why: a
failing write, a stopped recorder, a state change not stored yet).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from typing import Any, Protocol

from sqlalchemy import Engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from server.settings import Settings

PACKAGE_NAME = "fes-station"
API_STARTING = "the station's API is starting: its database is not open yet"
DEVICES_STARTING = "the station's devices are starting"


class RuntimeStatus(Protocol):
    """What the health check asks of the control runtime (the station's runtime plugs in here)."""

    def device_status(self) -> dict[str, Any]:
        """Per device: connected, last error, firmware, … (JSON-ready)."""
        ...

    def timing_statistics(self) -> dict[str, float]:
        """Loop timing: period, lateness percentiles, overrun count, … (JSON-ready)."""
        ...


@dataclass(frozen=True, slots=True)
class DatabaseHealth:
    reachable: bool
    backend: str


@dataclass(frozen=True, slots=True)
class HealthReport:
    status: str
    database: DatabaseHealth
    version: str
    station_id: str
    problems: list[str]
    """Why the status is ``degraded`` (empty when ``ok``)."""
    # None until a control runtime is attached to the app.
    devices: dict[str, Any] | None
    runtime_timing: dict[str, float] | None


def package_version() -> str:
    """The installed version of FES Station ("unknown" when run from an uninstalled tree)."""
    try:
        return version(PACKAGE_NAME)
    except PackageNotFoundError:
        return "unknown"


def check_health(
    engine: Engine,
    settings: Settings,
    runtime: RuntimeStatus | None,
    recording_problem: Callable[[], str | None] = lambda: None,
    *,
    starting: bool = False,
) -> HealthReport:
    """Probe the database with ``SELECT 1``, ask what of the session is not being stored and
    collect the runtime's report, if any."""
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
        reachable = True
    except SQLAlchemyError:
        reachable = False
    problems = [] if reachable else ["the database is unreachable"]
    recording = recording_problem()
    if recording is not None:
        problems.append(recording)
    if starting:
        problems.append(DEVICES_STARTING)
    return HealthReport(
        status="starting" if starting else "degraded" if problems else "ok",
        database=DatabaseHealth(reachable=reachable, backend=engine.dialect.name),
        version=package_version(),
        station_id=settings.station_id,
        problems=problems,
        devices=None if runtime is None else runtime.device_status(),
        runtime_timing=None if runtime is None else runtime.timing_statistics(),
    )


def api_starting_report(settings: Settings) -> HealthReport:
    """The report before the API has opened the database (``fes-station serve`` answers while
    it imports the API and migrates the database): nothing is probed, so the database counts
    as not reachable yet, and the devices are not being built yet either."""
    return HealthReport(
        status="starting",
        database=DatabaseHealth(
            reachable=False, backend=make_url(settings.database_url).get_backend_name()
        ),
        version=package_version(),
        station_id=settings.station_id,
        problems=[API_STARTING, DEVICES_STARTING],
        devices=None,
        runtime_timing=None,
    )
