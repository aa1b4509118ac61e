"""``fes-station serve`` starts the clinician UI once the API listens and the station is ready,
with the app's services: what it prints, and a UI that fails to start stops the server and is
raised."""

from __future__ import annotations

import io
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar, cast

import pytest
import uvicorn
from fastapi import FastAPI

import web.clinician_ui
from fes_station.serve import LateClinicianUi
from server.settings import Settings
from server.station_service import Station
from web.panel_context import UiServices


class _Ui:
    """Stands in for the viser UI: records how it was made and whether it was stopped."""

    made: ClassVar[list[tuple[UiServices, dict[str, Any]]]] = []
    stopped: ClassVar[int] = 0

    def __init__(self, services: UiServices, **kwargs: Any) -> None:
        _Ui.made.append((services, kwargs))
        self.port = services.settings.viser_port + 1  # viser moved on: the bound port is printed

    def stop(self) -> None:
        _Ui.stopped += 1


class _Unstartable:
    def __init__(self, services: UiServices, **kwargs: Any) -> None:
        raise OSError("cannot bind")


def _app(tmp_path: Path) -> FastAPI:
    """Stands in for the app: the UI only reads its state."""
    settings = Settings(data_dir=tmp_path, host="0.0.0.0", ui_host="127.0.0.1", viser_port=18080)
    state = SimpleNamespace(
        settings=settings,
        session_factory="factory",
        sessions="sessions",
        login_throttle="throttle",
        users="users",
        live="live",
    )
    return cast(FastAPI, SimpleNamespace(state=state))


def test_the_ui_starts_on_start_with_the_apps_services_prints_its_port_and_stops(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(web.clinician_ui, "ClinicianUi", _Ui)
    _Ui.made, _Ui.stopped = [], 0
    station, out, server = (
        cast(Station, object()),
        io.StringIO(),
        SimpleNamespace(should_exit=False),
    )
    app = _app(tmp_path)
    ui = LateClinicianUi(out)
    assert _Ui.made == []  # nothing before the API has started and the station is ready
    ui.start(cast(uvicorn.Server, server), app, station)
    ui.stop()
    [(services, kwargs)] = _Ui.made
    assert services == UiServices(app.state.settings, "factory", "sessions", station)  # type: ignore[arg-type]
    assert kwargs == {"throttle": "throttle", "directory": "users", "live": "live"}
    assert _Ui.stopped == 1
    # The UI's own host, not the API's 0.0.0.0.
    assert out.getvalue() == "Clinician UI: http://127.0.0.1:18081/\n"
    assert server.should_exit is False


def test_a_ui_that_cannot_start_stops_the_server_and_is_raised(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(web.clinician_ui, "ClinicianUi", _Unstartable)
    out, server = io.StringIO(), SimpleNamespace(should_exit=False)
    ui = LateClinicianUi(out)
    ui.start(cast(uvicorn.Server, server), _app(tmp_path), cast(Station, object()))
    with pytest.raises(OSError, match="cannot bind"):
        ui.stop()
    assert server.should_exit is True
    assert out.getvalue() == ""


def test_a_ui_never_started_stops_quietly() -> None:
    LateClinicianUi(io.StringIO()).stop()
