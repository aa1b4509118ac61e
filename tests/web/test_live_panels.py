"""The live panels on a live viser server (port 0), refreshed with frames of a real simulated
session (the real app, virtual clock), their handles driven by assigning ``.value``.

Each tab is a :class:`~tests.web.socket_tab.SocketTab`: a real viser client without a
browser, whose received notifications the tests read; the frames come from the
station's ring (the last 10 s); events are the session's stored log, newest first.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import viser
from sqlalchemy.engine import URL

from control_core.gain_tuning import design_gain_from_curve
from control_core.joint_angle import design_angle_controller
from control_core.reference_shaping import NominalResponseShaper
from control_core.signals import SAMPLE_PERIOD_S
from server.runtime.runtime import ControlRuntime
from server.security import Role
from server.services.live import POLL_TICKS
from server.services.live_window import WINDOW_TICKS
from server.station_service import StationStatus
from tests import budgets
from tests.server.station_api import HOLD, StationApi, station_api
from tests.waiting import wait_until
from tests.web.app_context import context_for, frame_of
from tests.web.socket_tab import SocketTab
from web.panel_context import LiveFrame, PanelContext
from web.panels import arm_view, events, live_control, live_plots
from web.panels.arm_view import recruitment_colour, yaw
from web.panels.live_control import slider_bounds

LONG_HOLD = {"phases": [{**HOLD["phases"][0], "duration_s": 40.0}]}
"""The shared hold for 40 s: long enough for a full 10 s window and a hundred refreshes."""
HOLD_TICKS = round(40.0 / SAMPLE_PERIOD_S)
BEFORE = 110
"""Protocol ticks run before the panels act (closed loop is established by then)."""
SETTLE = 200
TARGET = 0.1


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[StationApi]:
    url = URL.create("sqlite", database=str(tmp_path_factory.mktemp("s") / "fes.sqlite3"))
    yield from station_api(url, tmp_path_factory.mktemp("data"), "station-a")


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


OpenTab = Callable[[Role], tuple[PanelContext, SocketTab]]


@pytest.fixture
def tab(api: StationApi, server: viser.ViserServer) -> Iterator[OpenTab]:
    """Opens tabs on the server logged in as a role; closes them after the test."""
    opened: list[SocketTab] = []

    def open_tab(role: Role) -> tuple[PanelContext, SocketTab]:
        opened.append(SocketTab(server))
        return context_for(api.app, opened[-1].client, role), opened[-1]

    yield open_tab
    for socket_tab in opened:
        socket_tab.close()


@pytest.fixture(scope="module")
def calibrated(api: StationApi) -> str:
    """A subject whose both muscles were calibrated and tuned by a session."""
    return api.calibrated_subject()


@pytest.fixture
def running(api: StationApi, calibrated: str) -> Iterator[int]:
    """A session (created by the researcher) holding 0 rad in angle control for 40 s, BEFORE
    ticks into its protocol; stopped afterwards."""
    session_id = api.armed_and_started(calibrated, LONG_HOLD)
    api.station.run_virtual(max_ticks=BEFORE)
    yield session_id
    api.end(session_id)


def runtime(api: StationApi) -> ControlRuntime:
    view = api.station.view
    assert view is not None
    return view.runtime


def test_live_plots_show_the_window_and_the_newest_numbers(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, _ = tab(Role.VIEWER)
    panel = live_plots.build(context)
    frame = frame_of(api.station)
    panel.refresh(frame)
    ticks = len(frame.window["t"])
    assert ticks == 2 + BEFORE  # the arm and start ticks, then the protocol's
    for chart, fields in panel._charts:
        assert len(chart.data) == len(fields) + 1
        assert {len(series) for series in chart.data} == {ticks}
        assert chart.data[0][-1] == 0.0
        np.testing.assert_array_equal(chart.data[1], frame.window[fields[0]])
    tables = {
        series.title: values.content for values, numbered in panel._values for series in numbered
    }
    assert "θ (rad)" not in tables  # the session-control panel's live number
    theta_ref = float(frame.window["theta_ref"][-1])
    assert (
        f'<td>θ_ref (rad)</td><td style="text-align: right">{theta_ref:.3f}</td>'
        in (tables["θ_ref (rad)"])
    )
    current = float(frame.window["stim_current_mA1"][-1])
    assert (
        f'<td>current ch 1 (mA)</td><td style="text-align: right">{current:.3f}</td>'
        in (tables["current ch 1 (mA)"])
    )
    api.station.run_virtual(max_ticks=WINDOW_TICKS)
    later = frame_of(api.station)
    panel.refresh(later)
    chart, _ = panel._charts[0]
    x = chart.data[0]  # every other tick of the full window, and the newest
    assert len(x) in (WINDOW_TICKS // 2, WINDOW_TICKS // 2 + 1)
    assert -10.0 <= x[0] < -10.0 + 2 * 0.036
    np.testing.assert_allclose(np.diff(x[:-1]), 2 * 0.036)


def updates_sent(socket: SocketTab, uuids: Collection[str], prop: str) -> dict[str, Any]:
    """The latest update of ``prop`` the socket received for each of ``uuids`` (by uuid)."""
    return {
        message["uuid"]: message["updates"][prop]
        for message in socket.received()
        if message["type"] == "GuiUpdateMessage"
        and message["uuid"] in uuids
        and prop in message["updates"]
    }


def test_each_chart_s_window_and_values_reach_the_tab_s_socket(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, socket = tab(Role.VIEWER)
    panel = live_plots.build(context)
    frame = frame_of(api.station)
    panel.refresh(frame)
    charts = {chart._impl.uuid: fields for chart, fields in panel._charts}
    tables = {values._impl.uuid: numbered for values, numbered in panel._values}
    wait_until(
        lambda: (
            len(updates_sent(socket, charts, "data")) == len(charts)
            and len(updates_sent(socket, tables, "content")) == len(tables)
        ),
        what="every chart's data and values table on the socket",
    )
    for uuid, data in updates_sent(socket, charts, "data").items():
        expected = live_plots.uplot_data(frame.window, charts[uuid])
        assert len(data) == len(expected) == len(charts[uuid]) + 1
        for received, series in zip(data, expected, strict=True):
            assert received.dtype == np.float64
            np.testing.assert_array_equal(received, series)
    for uuid, content in updates_sent(socket, tables, "content").items():
        assert content == live_plots.newest_values_html(tables[uuid], frame.window)


def test_the_target_slider_holds_the_angle_along_the_nominal_response(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, client = tab(Role.CLINICIAN)
    panel = live_control.build(context)
    panel.refresh(frame_of(api.station))
    assert not panel.target.disabled
    snapshot = api.ok(api.get(f"/sessions/{running}"))["parameter_snapshot"]
    assert (panel.target.min, panel.target.max) == slider_bounds(tuple(snapshot["angle_range_rad"]))
    assert panel.target.value == 0.0  # where the loop's reference was

    panel.target.value = TARGET  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    override = runtime(api).setpoint_override
    assert override.holding
    assert override.theta_target == TARGET
    assert panel.mode.content == "Setpoints: manual, θ_ref 0.100 rad, Tcc_d 0.050 rad/s²"
    other_context, _ = tab(Role.CLINICIAN)  # another tab sees the hold
    other = live_control.build(other_context)
    other.refresh(frame_of(api.station))
    assert other.mode.content == panel.mode.content
    api.station.run_virtual(max_ticks=SETTLE)
    window = frame_of(api.station).window
    reference = window["theta_ref"][window["theta_ref"] != 0.0]
    parameters = runtime(api).tick.pipeline.config.parameters
    per_tick = NominalResponseShaper.for_design(
        design_angle_controller(parameters.plant, parameters.controller)
    )
    expected = [per_tick.step(TARGET) for _ in range(len(reference))]
    assert len(reference) >= SETTLE
    np.testing.assert_allclose(reference, expected, rtol=1e-9)
    assert abs(window["theta"][-1] - TARGET) < 0.005  # the arm got there

    panel.to_protocol.value = True  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    assert not runtime(api).setpoint_override.holding
    assert panel.mode.content == "Setpoints: protocol"
    other.refresh(frame_of(api.station))
    assert other.mode.content == "Setpoints: protocol"
    assert client.notifications() == []


def test_apply_and_revert_of_a_pole_change_the_gain_and_back(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, client = tab(Role.RESEARCHER)  # the session's creator
    panel = live_control.build(context)
    panel.refresh(frame_of(api.station))
    controls = panel.muscles[1]
    assert controls.revert.disabled  # nothing applied yet
    config = runtime(api).tick.pipeline.config
    before = config.muscle(1).lambda_gain
    muscle = config.muscle(1)
    procedure = muscle.gain_tuning
    assert muscle.recruitment_curve is not None
    designed = design_gain_from_curve(
        muscle.recruitment_curve,
        lambda_operating=procedure.lambda_operating,
        pole=0.8,
        time_constant_s=None,
        period_s=config.parameters.plant.Ta,
        robust=procedure.robust,
    ).gain
    assert designed != pytest.approx(before)

    controls.pole.value = 0.8  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    controls.apply.value = True  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    assert runtime(api).tick.pipeline.config.muscle(1).lambda_gain == pytest.approx(designed)
    assert not controls.revert.disabled
    assert controls.gain.content == f"Gain {designed:.3f} (pole 0.800); before {before:.3f}"

    controls.revert.value = True
    assert runtime(api).tick.pipeline.config.muscle(1).lambda_gain == pytest.approx(before)
    assert controls.revert.disabled
    assert runtime(api).tick.pipeline.config.muscle(2).lambda_gain == config.muscle(2).lambda_gain
    assert client.notifications() == []


def test_a_viewer_cannot_steer_and_a_refusal_is_a_notification(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, client = tab(Role.VIEWER)
    panel = live_control.build(context)
    panel.refresh(frame_of(api.station))
    handles = [panel.target, panel.cocontraction, panel.to_protocol]
    for controls in panel.muscles.values():
        handles += [controls.pole, controls.apply, controls.revert]
    assert all(handle.disabled for handle in handles)
    assert panel.state.content == "*the viewer role watches only*"
    log = events.build(context)
    assert log.note.disabled
    assert log.add.disabled

    panel.target.value = TARGET  # type: ignore[misc]  # what a forged message would do: the service decides
    assert not runtime(api).setpoint_override.holding
    [(title, body)] = client.notifications()
    assert title == "Setpoints: refused"
    assert body == "the viewer role may not set the setpoints of a session"


def test_controls_grey_out_while_the_session_is_paused(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, _ = tab(Role.CLINICIAN)
    panel = live_control.build(context)
    panel.refresh(frame_of(api.station))
    assert not panel.target.disabled
    api.ok(api.post(f"/sessions/{running}/pause", Role.CLINICIAN))
    api.station.run_virtual(max_ticks=2)
    panel.refresh(frame_of(api.station))
    assert panel.target.disabled
    assert panel.muscles[2].apply.disabled
    assert panel.state.content == f"*session {running} is paused*"


def stored_events(api: StationApi, session_id: int) -> list[dict[str, Any]]:
    """The session's event log as stored, newest first (the live stream sends the same
    fields; the app's own live publisher takes the live view's events)."""
    return api.ok(api.get(f"/sessions/{session_id}/events"))[::-1]


def test_an_annotation_is_stored_and_the_log_reads_in_words(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, client = tab(Role.CLINICIAN)
    panel = events.build(context)
    wait_until(
        lambda: any(event["kind"] == "armed" for event in stored_events(api, running)),
        what="the arming to be recorded",
    )
    log = stored_events(api, running)
    panel.refresh(replace(frame_of(api.station), events=log))
    lines = panel.log.content.split("  \n")
    assert lines == [events.event_words(event) for event in log]  # newest first
    assert any(" Armed — " in line for line in lines)

    panel.note.value = "  arm feels heavy "  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    panel.add.value = True  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    notes = [event for event in stored_events(api, running) if event["kind"] == "annotation"]
    assert [(note["message"], note["data"]["by"]) for note in notes] == [
        ("arm feels heavy", "clin")
    ]
    assert panel.note.value == ""
    panel.refresh(replace(frame_of(api.station), events=stored_events(api, running)))
    assert panel.log.content.split("  \n")[0].endswith(" Note by clin — arm feels heavy")
    panel.add.value = True  # type: ignore[misc]  # an empty note is refused
    assert client.notifications() == [("Annotation: refused", "note: write a note first")]


def test_the_arm_view_follows_theta_and_the_recruitment(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, client = tab(Role.VIEWER)
    panel = arm_view.build(context)
    np.testing.assert_allclose(client.client.camera.position, arm_view.CAMERA_POSITION)
    np.testing.assert_allclose(client.client.camera.look_at, arm_view.CAMERA_LOOK_AT)
    frame = frame_of(api.station)
    panel.refresh(frame)
    window = frame.window
    np.testing.assert_allclose(panel._arm.wxyz, yaw(float(window["theta"][-1])))
    np.testing.assert_allclose(panel._ghost.wxyz, yaw(float(window["theta_ref"][-1])))
    for muscle, deltoid in enumerate(panel._deltoids, start=1):
        assert tuple(deltoid.color) == recruitment_colour(float(window[f"lambda_hat{muscle}"][-1]))
    snapshot = api.ok(api.get(f"/sessions/{running}"))["parameter_snapshot"]
    assert panel._range_of == tuple(snapshot["angle_range_rad"])
    arc = panel._range[0]
    low, high = snapshot["angle_range_rad"]
    np.testing.assert_allclose(arc.points[[0, -1]], arm_view.range_arc(low, high)[[0, -1]])  # type: ignore[attr-defined]


def test_the_arm_view_moves_at_most_once_a_period_and_by_a_visible_step(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, _ = tab(Role.VIEWER)
    panel = arm_view.build(context)
    frame = frame_of(api.station)
    t = float(frame.window["t"][-1])

    def at(seconds: float, theta: float) -> LiveFrame:
        """The frame with its newest tick ``seconds`` after ``t``, at ``theta``."""
        window = {name: column.copy() for name, column in frame.window.items()}
        window["t"][-1], window["theta"][-1] = t + seconds, theta
        return replace(frame, window=window)

    panel.refresh(at(0.0, 0.1))
    np.testing.assert_allclose(panel._arm.wxyz, yaw(0.1))
    panel.refresh(at(arm_view.MOVE_PERIOD_S - 0.036, 0.2))  # a poll before the period ends
    np.testing.assert_allclose(panel._arm.wxyz, yaw(0.1))
    panel.refresh(at(arm_view.MOVE_PERIOD_S, 0.3))
    np.testing.assert_allclose(panel._arm.wxyz, yaw(0.3))
    panel.refresh(at(-t, 0.05))  # a new session's first tick (t = 0) moves it at once
    np.testing.assert_allclose(panel._arm.wxyz, yaw(0.05))
    panel.refresh(at(-t + arm_view.MOVE_PERIOD_S, 0.052))  # less than a visible step
    np.testing.assert_allclose(panel._arm.wxyz, yaw(0.05))
    panel.refresh(at(-t + 2 * arm_view.MOVE_PERIOD_S, 0.05 + 2 * arm_view.VISIBLE_STEP_RAD))
    np.testing.assert_allclose(panel._arm.wxyz, yaw(0.05 + 2 * arm_view.VISIBLE_STEP_RAD))


def test_before_any_session_the_panels_show_nothing_and_cannot_act(
    api: StationApi, tab: OpenTab
) -> None:
    context, client = tab(Role.CLINICIAN)
    idle = LiveFrame(
        StationStatus("station-a", None, False, "disarmed", False, False, [], 0, None, None), {}
    )
    plots = live_plots.build(context)
    arm = arm_view.build(context)
    control = live_control.build(context)
    log = events.build(context)
    for panel in (plots, arm, control, log):
        panel.refresh(idle)
    chart, fields = plots._charts[0]
    assert [len(series) for series in chart.data] == [1] * (len(fields) + 1)
    assert np.isnan(np.concatenate(chart.data[1:])).all()  # one point that draws nothing
    assert arm._range == ()  # no safe range to draw yet
    assert control.target.disabled
    assert control.state.content == "*no session on this station yet*"
    assert log.log.content == "*No events yet.*"
    log.note.value = "a note"  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    log.add.value = True  # type: ignore[misc]  # viser defines the setter apart from the getter, which mypy misreads
    assert client.notifications() == [("Annotation: refused", "no session to annotate yet")]


@pytest.mark.timing
def test_a_live_plots_refresh_stays_within_its_budget(
    api: StationApi, tab: OpenTab, running: int
) -> None:
    context, _ = tab(Role.VIEWER)
    panel = live_plots.build(context)
    refreshes, ticks_per_refresh = 100, POLL_TICKS  # the publisher's period
    # Every refresh shows a running session's full 10 s window (the session outlasts them all).
    assert BEFORE + WINDOW_TICKS + refreshes * ticks_per_refresh < HOLD_TICKS
    api.station.run_virtual(max_ticks=WINDOW_TICKS)
    durations = []
    for _ in range(refreshes):
        assert api.station.run_virtual(max_ticks=ticks_per_refresh) == ticks_per_refresh
        frame = frame_of(api.station)
        start = time.perf_counter()
        panel.refresh(frame)
        durations.append(time.perf_counter() - start)
    p50, p95 = np.percentile(durations, [50, 95])
    print(f"live plots refresh: p50 {1e3 * p50:.2f} ms, p95 {1e3 * p95:.2f} ms")
    assert p95 <= budgets.UI_LIVE_PLOTS_REFRESH_P95_S
