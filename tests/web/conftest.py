"""A simulated station's API for the module and a clinician UI on it (port 0, its own clock)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import viser
from sqlalchemy.engine import URL

from tests.server.station_api import StationApi, station_api
from tests.web.socket_tab import SocketTab
from tests.web.ui_harness import FakeClock, ui_on
from web.clinician_ui import ClinicianUi


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[StationApi]:
    url = URL.create("sqlite", database=str(tmp_path_factory.mktemp("s") / "fes.sqlite3"))
    yield from station_api(url, tmp_path_factory.mktemp("data"), "station-ui")


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def ui(api: StationApi, clock: FakeClock) -> Iterator[ClinicianUi]:
    """The UI on the station's services; fed by the test (``ui.publish``), not the publisher."""
    ui = ui_on(api, clock, live=False)
    yield ui
    ui.stop()


@pytest.fixture
def sockets() -> Iterator[list[SocketTab]]:
    opened: list[SocketTab] = []
    yield opened
    for socket in opened:
        socket.close()


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    """A bare viser server on a free loopback port, for panels built without the UI."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()
