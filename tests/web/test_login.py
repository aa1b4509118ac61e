"""Login per tab: before it only the login form; the REST login's passwords, roles and throttle;
the Log out button and the idle logout; a page of another origin is refused."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import ValidationError
from websockets.exceptions import ConnectionClosed

from server.security import Role
from server.services.live_window import LiveSnapshot
from server.services.login_throttle import LoginThrottle
from server.settings import Settings
from tests.server.api_settings import PASSWORD
from tests.server.station_api import USERS, StationApi
from tests.waiting import wait_until
from tests.web.socket_tab import SocketTab, open_socket
from tests.web.ui_harness import FakeClock, click, handle, labels, log_in, open_tab
from web.clinician_ui import FOREIGN_ORIGIN_CLOSE_CODE, ClinicianUi
from web.origin import allowed_origins, origin_allowed
from web.panel_context import LiveFrame
from web.panels import PANELS
from web.panels.emergency_stop import EmergencyStopPanel
from web.panels.session_control import SessionControlPanel

LOGIN_FORM = ["Username", "Password", "Log in"]


def test_an_unauthenticated_tab_has_the_login_form_only(
    ui: ClinicianUi, sockets: list[SocketTab]
) -> None:
    tab = open_tab(ui, sockets)
    assert labels(tab) == LOGIN_FORM
    assert tab.user is None
    assert tab.panels == []
    # The GUI every client shares holds nothing (no status, no session, no subject).
    assert ui.server.gui._container_handle_from_uuid["root"]._children == {}


def test_an_unauthenticated_socket_receives_the_login_form_and_nothing_else(
    api: StationApi, ui: ClinicianUi, sockets: list[SocketTab]
) -> None:
    watcher = open_tab(ui, sockets)
    clinician = open_tab(ui, sockets)
    log_in(clinician, USERS[Role.CLINICIAN], PASSWORD)
    code = api.subject()
    session_id = api.session(code)
    try:
        ui.publish(LiveSnapshot(api.app.state.station.status(), {}))
        wait_until(lambda: clinician.refreshes > 0, what="the clinician's tab to refresh")
        [control] = [p for p in clinician.panels if isinstance(p, SessionControlPanel)]
        assert code in control.summary.content  # the logged-in tab shows the subject
        watcher.notify("end of test", "marker")  # after everything the other tab was sent
        received = repr(sockets[0].received_until("end of test"))
    finally:
        api.ok(api.post(f"/sessions/{session_id}/stop", Role.CLINICIAN))
    assert "'label': 'Username'" in received
    assert "'label': 'Password'" in received
    assert "'label': 'Log in'" in received
    for secret in (code, "EMERGENCY STOP", "θ", "Session", "Supervisor", "Logged in as"):
        assert secret not in received, secret


def test_a_clinician_logs_in_sees_the_panels_and_logs_out(
    ui: ClinicianUi, sockets: list[SocketTab]
) -> None:
    tab = open_tab(ui, sockets)
    log_in(tab, USERS[Role.CLINICIAN], PASSWORD)
    assert tab.user is not None
    assert tab.user.role is Role.CLINICIAN
    shown = labels(tab)
    assert shown[0] == "EMERGENCY STOP"  # on top, outside every folder
    assert {"Log out", "Arm", "Start", "Pause", "Resume", "Stop", "θ (rad)"} <= set(shown)
    assert not {"Username", "Password", "Log in"} & set(shown)
    panels = [type(panel) for panel in tab.panels]
    assert panels[:2] == [EmergencyStopPanel, SessionControlPanel]
    assert len(panels) == 1 + len(PANELS)  # the EMERGENCY STOP, then every registered panel
    click(tab, "Log out")
    assert tab.user is None
    assert labels(tab) == LOGIN_FORM


def test_a_wrong_password_is_refused_and_the_tab_stays_on_the_login_form(
    ui: ClinicianUi, sockets: list[SocketTab]
) -> None:
    tab = open_tab(ui, sockets)
    assert tab.log_in(USERS[Role.CLINICIAN], "not the password") is False
    assert tab.user is None
    assert labels(tab) == LOGIN_FORM


@pytest.fixture
def still_throttle(api: StationApi, ui: ClinicianUi, clock: FakeClock) -> Iterator[None]:
    """One throttle for the UI and REST on the test's clock: its waits cannot run out while a
    slow machine hashes the next password."""
    state = api.app.state
    kept = state.login_throttle
    state.login_throttle = ui.throttle = LoginThrottle(kept.policy, clock)
    yield
    state.login_throttle = ui.throttle = kept


@pytest.mark.usefixtures("still_throttle")
def test_repeated_failures_are_throttled_with_the_wait_shown(
    api: StationApi,
    ui: ClinicianUi,
    sockets: list[SocketTab],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    tab = open_tab(ui, sockets)
    shown: list[tuple[str, str]] = []
    monkeypatch.setattr(tab, "notify", lambda title, body, error=False: shown.append((title, body)))
    free = api.app.state.settings.login_free_failures_per_user
    for _ in range(free + 1):
        assert tab.log_in(USERS[Role.RESEARCHER], "wrong") is False
    # Throttled now: even the right password waits, and the wait is named.
    assert tab.log_in(USERS[Role.RESEARCHER], PASSWORD) is False
    title, body = shown[-1]
    assert title == "Log in refused"
    assert "too many failed logins" in body
    assert "try again in" in body
    assert tab.user is None
    # The throttle is the REST login's: the REST API refuses the same username now.
    response = api.client.post(
        "/api/v1/auth/token", data={"username": USERS[Role.RESEARCHER], "password": PASSWORD}
    )
    assert response.status_code == 429


def test_an_idle_tab_is_logged_out_after_the_setting(
    api: StationApi, ui: ClinicianUi, clock: FakeClock, sockets: list[SocketTab]
) -> None:
    tab = open_tab(ui, sockets)
    log_in(tab, USERS[Role.VIEWER], PASSWORD)
    idle_s = api.app.state.settings.ui_idle_logout_s
    assert idle_s == 900.0
    frame = LiveFrame(api.app.state.station.status(), {})
    clock.now += idle_s - 1.0
    tab.refresh(frame)
    assert tab.user is not None
    tab.touch()  # an interaction: the idle time starts again
    clock.now += idle_s - 1.0
    tab.refresh(frame)
    assert tab.user is not None
    # What the browser sends when the user edits an input counts as an interaction too.
    clock.now += 2.0
    sockets[-1].send_edit(handle(tab, "θ (rad)"), 0.5)
    wait_until(lambda: tab.idle_for() == 0.0, what="the edit to reach the UI")
    tab.refresh(frame)
    assert tab.user is not None
    # Idle too long: the next frame the publisher hands the tab logs it out (on its thread).
    clock.now += idle_s + 1.0
    ui.publish(LiveSnapshot(frame.status, {}))
    # The user is dropped before the form is rebuilt: wait for the whole logout.
    wait_until(lambda: tab.user is None and labels(tab) == LOGIN_FORM, what="the idle logout")


@pytest.mark.parametrize("origin", ["http://evil.example", "http://127.0.0.1:1"])
def test_a_page_of_another_origin_is_refused(ui: ClinicianUi, origin: str) -> None:
    with open_socket(ui.server, origin) as socket, pytest.raises(ConnectionClosed) as closed:
        socket.recv(timeout=5.0)
    assert closed.value.rcvd is not None
    assert closed.value.rcvd.code == FOREIGN_ORIGIN_CLOSE_CODE
    assert ui.tabs == {}


def test_the_ui_settings_default_to_loopback_and_fifteen_minutes(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, host="0.0.0.0")
    assert settings.ui_host == "127.0.0.1"  # not the API's host
    assert settings.ui_idle_logout_s == 900.0
    assert settings.ui_allowed_origins == ()
    with pytest.raises(ValidationError, match="ui_idle_logout_s"):
        Settings(data_dir=tmp_path, ui_idle_logout_s=1.0)


def test_the_allowed_origins_are_the_uis_own_and_the_configured_ones() -> None:
    allowed = allowed_origins("10.0.0.5", 8080, ["https://Station.Clinic.example/"])
    assert origin_allowed("http://127.0.0.1:8080", allowed)
    assert origin_allowed("http://localhost:8080", allowed)
    assert origin_allowed("http://10.0.0.5:8080", allowed)
    assert origin_allowed("https://station.clinic.example", allowed)
    assert origin_allowed(None, allowed)  # not a web page: a login is still needed
    assert not origin_allowed("http://127.0.0.1:8081", allowed)
    assert not origin_allowed("http://evil.example:8080", allowed)
    assert not origin_allowed("null", allowed)
    # A wildcard bind names no host of its own: loopback and the configured origins only.
    assert not origin_allowed("http://0.0.0.0:8080", allowed_origins("0.0.0.0", 8080))
