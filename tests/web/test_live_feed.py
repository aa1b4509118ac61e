"""One live feed: the live publisher's thread hands the UI one frame per poll at a bounded rate;
every logged-in tab gets the same frame, a slow tab skips to the latest (no backlog) without
holding up the publisher, and a panel that raises is shown and does not stop the others."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from server.runtime.runtime import RUNTIME_RECORD_FIELDS
from server.security import Role
from server.services.live import POLL_INTERVAL_S
from server.services.live_window import WINDOW_TICKS, LiveSnapshot
from tests.server.api_settings import PASSWORD
from tests.server.station_api import USERS, StationApi
from tests.waiting import wait_until
from tests.web.socket_tab import SocketTab
from tests.web.ui_harness import FakeClock, handle, log_in, open_tab, ui_on
from web.clinician_ui import ClinicianUi
from web.panel_context import LiveFrame, PanelContext
from web.panels import PANELS
from web.panels.emergency_stop import EmergencyStopPanel


@dataclass
class Recorder:
    """A panel that records the frames it is given; blocks in refresh until released."""

    release: threading.Event = field(default_factory=threading.Event)
    frames: list[LiveFrame] = field(default_factory=list)
    threads: set[str] = field(default_factory=set)

    def refresh(self, frame: LiveFrame) -> None:
        self.frames.append(frame)
        self.threads.add(threading.current_thread().name)
        self.release.wait()


class Broken:
    def refresh(self, frame: LiveFrame) -> None:
        raise RuntimeError("this panel is broken")


RECORDERS: list[Recorder] = []


def recording_panel(_context: PanelContext) -> Recorder:
    RECORDERS.append(Recorder())
    return RECORDERS[-1]


def broken_panel(_context: PanelContext) -> Broken:
    return Broken()


@pytest.fixture
def test_ui(api: StationApi, clock: FakeClock) -> Iterator[ClinicianUi]:
    RECORDERS.clear()
    ui = ui_on(api, clock, live=False, panels=[broken_panel, recording_panel])
    yield ui
    for recorder in RECORDERS:
        recorder.release.set()
    ui.stop()


def _snapshot(api: StationApi) -> LiveSnapshot:
    return LiveSnapshot(api.app.state.station.status(), {})


def test_every_tab_gets_the_same_frame_and_a_slow_one_only_the_latest(
    api: StationApi, test_ui: ClinicianUi, sockets: list[SocketTab]
) -> None:
    slow, quick = open_tab(test_ui, sockets), open_tab(test_ui, sockets)
    for tab in (slow, quick):
        log_in(tab, USERS[Role.VIEWER], PASSWORD)
    slow_panel, quick_panel = RECORDERS
    quick_panel.release.set()
    test_ui.publish(_snapshot(api))
    wait_until(lambda: len(slow_panel.frames) == 1, what="the slow tab's first refresh")
    # The slow tab is stuck in its first refresh; ten more polls must not wait for it.
    snapshots = [_snapshot(api) for _ in range(10)]
    for snapshot in snapshots:
        test_ui.publish(snapshot)
    wait_until(lambda: quick.refreshes >= 2, what="the quick tab's refreshes")
    slow_panel.release.set()
    wait_until(lambda: slow.refreshes == 2, what="the slow tab's second refresh")
    assert len(slow_panel.frames) == 2  # the first and the latest: no backlog
    assert slow_panel.frames[1].status is snapshots[-1].status
    wait_until(lambda: quick_panel.frames[-1].status is snapshots[-1].status, what="the latest")
    # One frame built per poll, handed to every tab.
    assert quick_panel.frames[-1] is slow_panel.frames[1]


def test_a_panel_that_raises_is_shown_once_and_the_others_refresh(
    api: StationApi,
    test_ui: ClinicianUi,
    sockets: list[SocketTab],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    tab = open_tab(test_ui, sockets)
    log_in(tab, USERS[Role.VIEWER], PASSWORD)
    RECORDERS[0].release.set()
    shown: list[str] = []
    monkeypatch.setattr(tab.client, "add_notification", lambda title, body, **_: shown.append(body))
    for _ in range(3):
        tab.refresh(LiveFrame(api.app.state.station.status(), {}))
    assert shown == ["test_live_feed stopped updating"]  # once, not at every refresh
    assert len(RECORDERS[0].frames) == 3
    [stop] = [panel for panel in tab.panels if isinstance(panel, EmergencyStopPanel)]
    assert stop.state.content.startswith("Stimulation: **disarmed")


def test_the_publisher_feeds_the_ui_at_its_poll_rate_not_faster(
    api: StationApi, clock: FakeClock, sockets: list[SocketTab]
) -> None:
    ui = ui_on(api, clock, live=True, panels=[recording_panel])
    RECORDERS.clear()
    try:
        tab = open_tab(ui, sockets)
        log_in(tab, USERS[Role.VIEWER], PASSWORD)
        [panel] = RECORDERS
        panel.release.set()
        start, first = time.monotonic(), tab.refreshes
        wait_until(lambda: tab.refreshes >= first + 10, what="ten refreshes")
        elapsed, frames = time.monotonic() - start, tab.refreshes - first
        # At most one frame per poll (+1 for a poll already under way at the start).
        assert frames <= elapsed / POLL_INTERVAL_S + 1
        # Panels refresh on the tab's own thread, never the publisher's (nor the control's).
        assert panel.threads == {f"ui-tab-{tab.client.client_id}"}
    finally:
        ui.stop()


def test_the_station_state_reaches_a_tab_through_the_publisher(
    api: StationApi, clock: FakeClock, sockets: list[SocketTab]
) -> None:
    RECORDERS.clear()
    ui = ui_on(api, clock, live=True, panels=[*PANELS, recording_panel])
    try:
        tab = open_tab(ui, sockets)
        log_in(tab, USERS[Role.CLINICIAN], PASSWORD)
        [recorder] = RECORDERS
        recorder.release.set()
        session_id = api.armed_and_started(api.subject())
        station = api.app.state.station
        [stop] = [panel for panel in tab.panels if isinstance(panel, EmergencyStopPanel)]
        wait_until(lambda: "armed" in stop.state.content, what="the armed state in the tab")
        station.run_virtual(max_ticks=WINDOW_TICKS + 20)  # the virtual clock: 10 s and more
        api.end(session_id)
        wait_until(
            lambda: len(recorder.frames[-1].window.get("t", ())) == WINDOW_TICKS,
            what="the session's last ticks in the tab's frame",
        )
        window = recorder.frames[-1].window
        assert set(window) == set(RUNTIME_RECORD_FIELDS)
        assert (np.diff(window["t"]) > 0).all()  # oldest first
        latest = station.status().latest
        assert latest is not None
        assert window["theta"][-1] == latest["theta"]
        assert handle(tab, "θ (rad)").value == round(latest["theta"], 3)
    finally:
        ui.stop()
