"""The benchmark's tab client (bench/viser_tab_client.py) against a live clinician UI: it logs in
through the login form over viser's protocol and records each `θ (rad)` value the tab is sent."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from bench.viser_tab_client import TabClient
from server.runtime.runtime import RUNTIME_RECORD_FIELDS
from server.security import Role
from server.services.live_window import LiveSnapshot
from tests.server.api_settings import PASSWORD
from tests.server.station_api import USERS, StationApi
from tests.waiting import wait_until
from web.clinician_ui import ClinicianUi
from web.panels.session_control import THETA_LABEL


def _snapshot(api: StationApi, theta: float) -> LiveSnapshot:
    latest = dict.fromkeys(RUNTIME_RECORD_FIELDS, 0.0) | {"theta": theta}
    status = dataclasses.replace(api.app.state.station.status(), latest=latest)
    return LiveSnapshot(status, {})


def _showing(client: TabClient, value: float) -> Callable[[], bool]:
    """A condition: the last θ the client received is ``value``."""
    return lambda: bool(client.arrivals) and client.arrivals[-1][1] == value


def test_the_tab_client_logs_in_and_records_each_theta_it_is_sent(
    api: StationApi, ui: ClinicianUi
) -> None:
    url = f"ws://127.0.0.1:{ui.port}"
    client = TabClient(
        url, f"http://127.0.0.1:{ui.port}", USERS[Role.CLINICIAN], PASSWORD, THETA_LABEL
    )
    client.start()
    try:
        wait_until(lambda: THETA_LABEL in client.uuids, what="the logged-in tab's θ number")
        before = time.monotonic()
        for theta in (0.1234, -0.0456):
            ui.publish(_snapshot(api, theta))
            shown = round(theta, 3)
            wait_until(_showing(client, shown), what=f"θ {shown} to arrive")
    finally:
        client.stop()
    assert [value for _, value in client.arrivals] == [0.123, -0.046]
    assert all(before <= arrived <= time.monotonic() for arrived, _ in client.arrivals)
