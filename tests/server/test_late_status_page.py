"""``fes-station serve`` starts the status page once the API listens and the station is ready:
what it prints, and a page that fails to start stops the server and is raised."""

from __future__ import annotations

import io
from pathlib import Path
from types import SimpleNamespace
from typing import ClassVar, cast

import pytest
import uvicorn

import web.status
from fes_station.serve import LateStatusPage
from server.settings import Settings
from server.station_service import Station


class _Page:
    """Stands in for the viser page: records how it was made and whether it was stopped."""

    made: ClassVar[list[tuple[object, str, int]]] = []
    stopped: ClassVar[int] = 0

    def __init__(self, station: object, *, host: str, port: int) -> None:
        _Page.made.append((station, host, port))
        self.port = port + 1  # viser moved on: the port it bound is printed

    def stop(self) -> None:
        _Page.stopped += 1


class _Unstartable:
    def __init__(self, station: object, *, host: str, port: int) -> None:
        raise OSError("cannot bind")


def _settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path, host="127.0.0.1", viser_port=18080)


def test_the_page_starts_on_start_prints_its_port_and_stops(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(web.status, "StatusPage", _Page)
    _Page.made, _Page.stopped = [], 0
    # Stand-ins: the page only hands the station on and sets the server's should_exit.
    station, out, server = (
        cast(Station, object()),
        io.StringIO(),
        SimpleNamespace(should_exit=False),
    )
    page = LateStatusPage(_settings(tmp_path), out)
    assert _Page.made == []  # nothing before the API listens and the station is ready
    page.start(cast(uvicorn.Server, server), station)
    page.stop()
    assert _Page.made == [(station, "127.0.0.1", 18080)]
    assert _Page.stopped == 1
    assert out.getvalue() == "Status page: http://127.0.0.1:18081/\n"
    assert server.should_exit is False


def test_a_page_that_cannot_start_stops_the_server_and_is_raised(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(web.status, "StatusPage", _Unstartable)
    out, server = io.StringIO(), SimpleNamespace(should_exit=False)
    page = LateStatusPage(_settings(tmp_path), out)
    page.start(cast(uvicorn.Server, server), cast(Station, object()))
    with pytest.raises(OSError, match="cannot bind"):
        page.stop()
    assert server.should_exit is True
    assert out.getvalue() == ""


def test_a_page_never_started_stops_quietly(tmp_path: Path) -> None:
    LateStatusPage(_settings(tmp_path), io.StringIO()).stop()
