"""The station built after the API listens: its states, a stop during the build, a failed build,
and the app meanwhile (health ``starting`` with 503, sessions refused with 409, then served)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import cast

import pytest
from sqlalchemy.engine import URL

from server.api import create_app
from server.security import Role
from server.station_service import Station
from server.station_startup import StartupState, StationStartup
from tests.server.api_settings import settings_for
from tests.server.station_api import PROTOCOL, StationApi, Wiring, logged_in
from tests.waiting import held, wait_until

DEADLINE_S = 20.0


class _Station:
    """Stands in for a built station: records what it was told."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    def shut_down(self, reason: str) -> None:
        self.calls.append(("shut_down", reason))

    def close(self, reason: str) -> None:
        self.calls.append(("close", reason))


def test_the_station_is_handed_on_once_built_in_the_order_asked() -> None:
    station = _Station()
    gate, build = held(lambda: cast(Station, station), DEADLINE_S)
    startup = StationStartup(build)
    handed: list[tuple[str, object]] = []
    startup.when_ready(lambda ready: handed.append(("app", ready)))
    startup.when_ready(lambda ready: handed.append(("page", ready)))
    startup.start()
    assert (startup.state, startup.station, handed) == (StartupState.STARTING, None, [])
    gate.set()
    wait_until(lambda: startup.state is StartupState.READY, DEADLINE_S, what="the build")
    assert handed == [("app", station), ("page", station)]
    assert startup.station is station
    startup.close("test over")
    assert station.calls == [("shut_down", "test over"), ("close", "test over")]


def test_a_stop_during_the_build_closes_the_station_and_hands_it_to_no_one() -> None:
    station = _Station()
    gate, build = held(lambda: cast(Station, station), DEADLINE_S)
    startup = StationStartup(build)
    handed: list[Station] = []
    startup.when_ready(handed.append)
    startup.start()
    startup.shut_down("the station received SIGTERM")
    assert startup.state is StartupState.STOPPED
    gate.set()
    wait_until(lambda: station.calls != [], DEADLINE_S, what="the late station to be closed")
    assert station.calls == [("close", "the station was stopped while it started")]
    assert handed == []
    assert startup.state is StartupState.STOPPED


def test_a_failed_build_is_reported_and_kept() -> None:
    failures: list[BaseException] = []

    def build() -> Station:
        raise OSError("no such port: /dev/ttyUSB7")

    startup = StationStartup(build, failures.append)
    handed: list[Station] = []
    startup.when_ready(handed.append)
    startup.start()
    wait_until(lambda: failures != [], DEADLINE_S, what="the failure")
    assert startup.state is StartupState.FAILED
    assert isinstance(startup.error, OSError)
    assert str(startup.error) == "no such port: /dev/ttyUSB7"
    assert (failures, handed, startup.station) == ([startup.error], [], None)
    startup.close("test over")  # nothing to close


@pytest.fixture
def starting(sqlite_url: URL, tmp_path: Path) -> Iterator[tuple[StationApi, threading.Event]]:
    """An app whose station is built (simulated, virtual clock) once the event is set."""
    settings = settings_for(tmp_path, sqlite_url)
    wiring = Wiring()
    gate, build = held(
        lambda: Station.from_config(settings.station_id, virtual=True, wrap_devices=wiring.wrap),
        DEADLINE_S,
    )
    startup = StationStartup(build)
    for api in logged_in(create_app(settings, station_startup=startup), wiring):
        startup.start()  # as serve does once the API listens
        yield api, gate
        gate.set()  # a build left waiting would hold the lifespan's close


def test_health_says_starting_with_503_and_sessions_wait_for_the_station(
    starting: tuple[StationApi, threading.Event],
) -> None:
    api, gate = starting
    code = api.subject()
    health = api.client.get("/api/v1/health")
    assert health.status_code == 503
    assert health.json()["status"] == "starting"
    assert health.json()["problems"] == ["the station's devices are starting"]
    assert health.json()["devices"] is None
    refused = api.post("/sessions", Role.RESEARCHER, {"subject_code": code, "protocol": PROTOCOL})
    assert refused.status_code == 409
    assert refused.json()["detail"] == (
        "station station-test is starting: its devices are not ready yet; retry once "
        "GET /health reports ok"
    )
    assert api.ok(api.get("/sessions")) == []  # the refusal stored nothing

    gate.set()
    wait_until(
        lambda: api.client.get("/api/v1/health").status_code == 200, DEADLINE_S, what="ready"
    )
    health = api.client.get("/api/v1/health").json()
    assert health["status"] == "ok"
    assert health["problems"] == []
    assert health["devices"]["stimulator"]["state"] == "ready"
    session_id = api.session(code)
    armed = api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))
    assert armed["state"] == "armed"
