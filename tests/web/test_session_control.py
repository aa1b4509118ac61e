"""The EMERGENCY STOP and the session-control panel drive the station's simulated session
through the services, as the REST API would; a viewer watches and cannot act."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from server.security import Role
from tests.server.api_settings import PASSWORD
from tests.server.station_api import USERS, StationApi
from tests.waiting import wait_until
from tests.web.socket_tab import SocketTab
from tests.web.ui_harness import click, handle, handles, log_in, open_tab
from web.clinician_ui import ClinicianUi
from web.panel_context import LiveFrame
from web.panels.emergency_stop import EmergencyStopPanel
from web.panels.session_control import SessionControlPanel
from web.ui_tab import UiTab


@pytest.fixture
def session(api: StationApi) -> Iterator[tuple[str, int]]:
    """A created session of a new subject; ended (if still open) after the test."""
    code = api.subject()
    session_id = api.session(code)
    yield code, session_id
    api.end(session_id)


def _state(api: StationApi, session_id: int) -> str:
    return api.ok(api.get(f"/sessions/{session_id}"))["state"]


def _tab(ui: ClinicianUi, sockets: list[SocketTab], role: Role) -> UiTab:
    tab = open_tab(ui, sockets)
    log_in(tab, USERS[role], PASSWORD)
    assert tab.user is not None
    return tab


def _armed_with_a_clinicians_tab(
    api: StationApi, ui: ClinicianUi, sockets: list[SocketTab], session_id: int
) -> UiTab:
    """A clinician's tab, and the session armed over REST."""
    tab = _tab(ui, sockets, Role.CLINICIAN)
    api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))
    return tab


def _panel(tab: UiTab) -> SessionControlPanel:
    [panel] = [p for p in tab.panels if isinstance(p, SessionControlPanel)]
    return panel


def test_arm_is_confirmed_in_a_modal_naming_the_subject_and_its_limits_then_the_buttons_drive_it(
    api: StationApi, ui: ClinicianUi, sockets: list[SocketTab], session: tuple[str, int]
) -> None:
    code, session_id = session
    tab = _tab(ui, sockets, Role.CLINICIAN)
    click(tab, "Arm")
    assert _state(api, session_id) == "created"  # nothing before the confirmation
    assert len(tab.client.gui._modal_handle_from_uuid) == 1
    text = "\n".join(h.content for h in handles(tab) if hasattr(h, "content"))
    assert f"subject **{code}**" in text
    assert "channel 1 (anterior_deltoid): ≤ 25.0 mA, ≤ 500.0 µs, ≤ 10000.0 nC" in text
    assert "channel 2 (posterior_deltoid): ≤ 25.0 mA" in text
    click(tab, "Arm now")
    assert tab.client.gui._modal_handle_from_uuid == {}
    assert _state(api, session_id) == "armed"
    for button, state in [("Start", "running"), ("Pause", "paused"), ("Resume", "running")]:
        click(tab, button)
        assert _state(api, session_id) == state, button
    click(tab, "Stop")
    assert api.wait_for_end(session_id)["state"] == "finished"


def test_the_supervisor_state_and_theta_are_shown_in_words_and_three_decimals(
    api: StationApi, ui: ClinicianUi, sockets: list[SocketTab], session: tuple[str, int]
) -> None:
    _, session_id = session
    tab = _armed_with_a_clinicians_tab(api, ui, sockets, session_id)
    station = api.app.state.station
    wait_until(lambda: station.status().latest is not None, what="a tick")
    status = station.status()
    tab.refresh(LiveFrame(status, {}))
    panel = _panel(tab)
    assert panel.supervisor.content == (
        "**Supervisor:** armed: stimulation allowed within the channel limits  \n"
        "**Faults:** no fault"
    )
    assert status.latest is not None
    assert handle(tab, "θ (rad)").value == round(status.latest["theta"], 3)
    assert f"**Session {session_id}**" in panel.summary.content


def test_a_viewer_watches_but_cannot_arm(
    api: StationApi,
    ui: ClinicianUi,
    sockets: list[SocketTab],
    session: tuple[str, int],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _, session_id = session
    tab = _tab(ui, sockets, Role.VIEWER)
    for button in ("Arm", "Start", "Pause", "Resume", "Stop"):
        assert handle(tab, button).disabled is True, button
    assert handle(tab, "EMERGENCY STOP").disabled is False  # anyone may stop
    shown: list[tuple[str, str]] = []
    monkeypatch.setattr(
        tab.client, "add_notification", lambda title, body, **_: shown.append((title, body))
    )
    # The service refuses too, should a disabled button be pressed anyway.
    assert _panel(tab).act("Arm") is None
    assert shown == [
        ("Arm: refused", "role 'viewer' may not arm_stimulation; ask a user with role clinician")
    ]
    assert _state(api, session_id) == "created"


def test_the_emergency_stop_latches_the_station_and_confirms_at_once(
    api: StationApi, ui: ClinicianUi, sockets: list[SocketTab], session: tuple[str, int]
) -> None:
    _, session_id = session
    tab = _armed_with_a_clinicians_tab(api, ui, sockets, session_id)
    api.ok(api.post(f"/sessions/{session_id}/start", Role.RESEARCHER))
    click(tab, "EMERGENCY STOP")
    [panel] = [p for p in tab.panels if isinstance(p, EmergencyStopPanel)]
    # Confirmed before the click returned, from the supervisor's state after the stop.
    assert panel.last is not None
    assert panel.last.state == "faulted"
    assert panel.state.content.startswith("**Stimulation off** (emergency stop): faulted")
    assert api.app.state.station.status().faulted is True
    ended = api.wait_for_end(session_id)
    assert ended["state"] == "aborted"


def test_a_session_created_elsewhere_is_shown_at_the_next_frame(
    api: StationApi, ui: ClinicianUi, sockets: list[SocketTab]
) -> None:
    """Creating a session changes nothing in the station's status (it runs nothing yet), so
    the panel reads the session again because the service counted one more created."""
    tab = _tab(ui, sockets, Role.CLINICIAN)
    panel = _panel(tab)
    idle = LiveFrame(api.app.state.station.status(), {})
    tab.refresh(idle)
    assert panel.summary.content == "**Session:** none open on this station"
    code = api.subject()
    session_id = api.session(code)  # over REST, as another tab or a script would
    try:
        tab.refresh(idle)  # the same status as before
        assert panel.summary.content == (f"**Session {session_id}** of subject **{code}**: created")
    finally:
        api.end(session_id)
