"""One live feed: the live publisher hands the UI one frame per poll at a bounded rate and the
WebSocket every third tick; every logged-in tab gets the same frame, a slow tab skips to the
latest (no backlog) without holding up the publisher, and a panel that raises is shown and does
not stop the others."""

from __future__ import annotations

import asyncio
import itertools
import json
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from bench.viser_tab_client import TabClient
from control_core.signals import SAMPLE_PERIOD_S
from server.runtime.runtime import RUNTIME_RECORD_FIELDS
from server.security import Role
from server.services.live import DECIMATION, POLL_TICKS, LivePublisher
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
from web.panels.session_control import THETA_LABEL
from web.ui_tab import UiTab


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


SINE_CONTROL = {
    "phases": [
        {
            "kind": "angle_control",
            "duration_s": 20.0,
            "reference": {
                "shape": "sine",
                "offset_rad": 0.08,
                "amplitude_rad": 0.12,
                "frequency_hz": 0.25,
            },
        }
    ]
}
"""Angle control following a sine: θ moves by about 0.01 rad per poll."""
SETTLE_TICKS = 56
"""2 s of angle control before the polls counted: θ follows the sine by then."""
POLLS = 30
"""Polls counted: 60 ticks, 2.16 s of the virtual clock."""


def _showing(browser: TabClient, value: float) -> Callable[[], bool]:
    return lambda: bool(browser.arrivals) and browser.arrivals[-1][1] == value


def _poll(api: StationApi, publisher: LivePublisher, tab: UiTab, browser: TabClient) -> float:
    """POLL_TICKS ticks on the virtual clock, one poll; θ as the tab then shows it, once its
    socket has it (viser would merge two updates the socket has not taken yet into one)."""
    assert api.station.run_virtual(max_ticks=POLL_TICKS) == POLL_TICKS
    refreshes = tab.refreshes
    publisher.publish_once()
    wait_until(lambda: tab.refreshes == refreshes + 1, what="the tab's refresh")
    value: float = handle(tab, THETA_LABEL).value
    wait_until(_showing(browser, value), what=f"θ {value} on the tab's socket")
    return value


def test_each_poll_of_a_moving_session_sends_a_new_theta_and_every_third_tick_once(
    api: StationApi, clock: FakeClock
) -> None:
    """One publisher polled by the test, POLL_TICKS ticks of the virtual clock apart: messages
    counted per virtual second, on the UI's socket and on the WebSocket's queue."""
    publisher = LivePublisher(api.station)
    loop = asyncio.new_event_loop()
    stream = publisher.subscribe(loop)
    RECORDERS.clear()
    ui = ui_on(api, clock, live=False, panels=[*PANELS, recording_panel])
    publisher.listen(ui.publish)
    origin = f"http://127.0.0.1:{ui.port}"
    browser = TabClient(
        f"ws://127.0.0.1:{ui.port}", origin, USERS[Role.CLINICIAN], PASSWORD, THETA_LABEL
    )
    session_id = api.armed_and_started(api.calibrated_subject(), SINE_CONTROL)
    browser.start()
    try:
        wait_until(lambda: len(RECORDERS) == 1, what="the tab's login")
        [tab] = ui.tabs.values()
        RECORDERS[0].release.set()
        api.station.run_virtual(max_ticks=SETTLE_TICKS)
        first = _poll(api, publisher, tab, browser)
        before = len(browser.arrivals)
        loop.run_until_complete(asyncio.sleep(0))
        while not stream.queue.empty():  # what the session sent before the polls counted
            stream.queue.get_nowait()
        shown = [_poll(api, publisher, tab, browser) for _ in range(POLLS)]
        loop.run_until_complete(asyncio.sleep(0))
        messages = [json.loads(stream.queue.get_nowait()) for _ in range(stream.queue.qsize())]
        assert RECORDERS[0].threads == {f"ui-tab-{tab.client.client_id}"}  # not the publisher's
    finally:
        browser.stop()
        ui.stop()
        loop.close()
        api.end(session_id)
    virtual_s = POLLS * POLL_TICKS * SAMPLE_PERIOD_S
    # The UI: a new θ at every poll but at the sine's turning points, each sent once.
    changed = [b for a, b in itertools.pairwise([first, *shown]) if a != b]
    assert len(changed) >= POLLS - 3
    assert [value for _, value in browser.arrivals[before:]] == changed
    assert len(changed) / virtual_s >= 10.0
    # The WebSocket: every third tick, one row a message, no message from a poll without one.
    ticks = [message for message in messages if message["type"] == "ticks"]
    assert [len(message["rows"]) for message in ticks] == [1] * (POLLS * POLL_TICKS // DECIMATION)
    seqs = [int(message["rows"][0][0]) for message in ticks]
    assert all(seq % DECIMATION == 0 for seq in seqs)
    assert np.diff(seqs).tolist() == [DECIMATION] * (len(seqs) - 1)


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
