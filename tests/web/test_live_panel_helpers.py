"""The pure helpers of the live panels, with real numbers: a window as uPlot's data, the arm's
geometry and colours, the safe range's arc, the revert pole, who may steer, events in words."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_core.errors import ParameterError
from control_core.gain_tuning import design_lambda_gain
from server.api.schemas import MAX_NOTES_LENGTH
from server.security import Role
from server.services.actor import Actor
from server.station_service import StationStatus
from web.panel_context import UiUser
from web.panels.arm_view import (
    RANGE_RADIUS_M,
    RECRUITED,
    RELAXED,
    UPPER_ARM_M,
    arm_tip,
    range_arc,
    range_limits,
    recruitment_colour,
    yaw,
)
from web.panels.events import checked_note, event_log, event_words
from web.panels.live_control import (
    pole_for_gain,
    setpoints_text,
    slider_bounds,
    steering_refusal,
)
from web.panels.live_plots import Series, newest_values_html, uplot_data
from web.panels.live_values import newest
from web.panels.session_facts import SessionFact

PERIOD_S = 0.036


def _ticks(count: int) -> dict[str, np.ndarray]:
    """``count`` ticks from t = 100 s (tick numbers 2778 on), θ = 0.001 × index."""
    return {"t": 100.0 + PERIOD_S * np.arange(count), "theta": 0.001 * np.arange(count)}


def test_uplot_data_keeps_every_other_tick_of_the_last_ten_seconds_and_the_newest() -> None:
    window = {**_ticks(500), "theta_ref": -np.ones(500)}  # 18 s of ticks
    data = uplot_data(window, ("theta_ref", "theta"))
    assert len(data) == 3
    # 10 s / 36 ms = 278 ticks (indices 222..499): the 139 of even tick number, and the newest
    assert {len(array) for array in data} == {140}
    x, theta_ref, theta = data
    assert x[-1] == 0.0
    assert x[0] == pytest.approx(-277 * PERIOD_S)
    np.testing.assert_allclose(np.diff(x[:-1]), 2 * PERIOD_S)
    assert theta[-1] == pytest.approx(0.499)  # the fields in the order asked for
    assert theta[0] == pytest.approx(0.001 * 222)
    assert theta[-2] == pytest.approx(0.001 * 498)
    assert set(theta_ref) == {-1.0}


def test_uplot_data_of_a_short_window_keeps_every_tick() -> None:
    x, theta = uplot_data(_ticks(150), ("theta",))
    assert len(x) == 150
    np.testing.assert_allclose(theta, 0.001 * np.arange(150))


def test_a_tick_drawn_stays_drawn_as_the_window_slides() -> None:
    def drawn(count: int) -> set[int]:  # the index of each tick a chart gets
        _, theta = uplot_data(_ticks(count), ("theta",))
        return set(np.rint(theta * 1000).astype(int).tolist())

    assert drawn(500) == {*range(222, 499, 2), 499}
    assert drawn(501) == set(range(224, 501, 2))
    assert drawn(502) == {*range(224, 501, 2), 501}


def test_uplot_data_of_an_empty_window_is_one_point_that_draws_nothing() -> None:
    data = uplot_data({}, ("theta", "theta_ref", "theta_nom"))
    assert [len(array) for array in data] == [1, 1, 1, 1]
    assert data[0][0] == 0.0
    assert all(math.isnan(array[0]) for array in data[1:])


def test_the_newest_values_are_a_table_of_titles_and_three_decimals() -> None:
    series = (Series("Td", "Td", "rad/s²", "#d62728"), Series("T_est", "T<est>", "1", "#1f77b4"))
    table = newest_values_html(
        series, {"Td": np.array([1.0, -0.12345]), "T_est": np.array([2.0, math.nan])}
    )
    assert table.count("<tr>") == 2
    assert '<td>Td (rad/s²)</td><td style="text-align: right">-0.123</td>' in table
    assert '<td>T&lt;est&gt; (1)</td><td style="text-align: right">—</td>' in table  # escaped, lost
    assert newest_values_html(series, {}).count("—") == 2  # before any tick


def test_newest_skips_lost_measurements() -> None:
    assert newest({"theta": np.array([0.1, 0.2])}, "theta") == 0.2
    assert newest({"theta": np.array([0.1, math.nan])}, "theta") is None
    assert newest({}, "theta") is None


def test_the_arm_points_along_x_at_zero_and_turns_counter_clockwise() -> None:
    assert arm_tip(0.0) == (UPPER_ARM_M, 0.0, 0.0)
    x, y, z = arm_tip(math.pi / 2)
    assert (x, y, z) == pytest.approx((0.0, 0.30, 0.0))
    x, y, _ = arm_tip(0.5)
    assert (x, y) == pytest.approx((0.30 * 0.8775826, 0.30 * 0.4794255))
    assert yaw(0.0) == (1.0, 0.0, 0.0, 0.0)
    assert yaw(math.pi) == pytest.approx((0.0, 0.0, 0.0, 1.0))


def test_recruitment_colour_runs_from_grey_to_red_and_clamps() -> None:
    assert recruitment_colour(0.0) == RELAXED == (190, 190, 190)
    assert recruitment_colour(1.0) == RECRUITED == (220, 30, 30)
    assert recruitment_colour(0.5) == (205, 110, 110)
    assert recruitment_colour(None) == RELAXED
    assert recruitment_colour(-0.3) == RELAXED
    assert recruitment_colour(1.7) == RECRUITED


def test_the_reachable_arc_runs_between_the_safe_range_limits() -> None:
    arc = range_arc(-0.2, 0.6)
    assert arc.shape == (33, 3)
    np.testing.assert_allclose(arc[0], (0.35 * math.cos(-0.2), 0.35 * math.sin(-0.2), 0.0), 1e-6)
    np.testing.assert_allclose(arc[-1], (0.35 * math.cos(0.6), 0.35 * math.sin(0.6), 0.0), 1e-6)
    np.testing.assert_allclose(np.hypot(arc[:, 0], arc[:, 1]), RANGE_RADIUS_M, rtol=1e-6)
    limits = range_limits(-0.2, 0.6)
    assert limits.shape == (2, 2, 3)
    np.testing.assert_allclose(limits[:, 0], 0.0)
    np.testing.assert_allclose(limits[:, 1], arc[[0, -1]], rtol=1e-6)


def test_the_target_slider_stays_strictly_inside_the_safe_range() -> None:
    low, high = slider_bounds((-0.2, 0.6))
    assert (low, high) == pytest.approx((-0.199, 0.599))


def test_the_revert_pole_designs_the_previous_gain_again() -> None:
    slope = 2.5
    previous = design_lambda_gain(slope, pole=0.8, time_constant_s=None, period_s=PERIOD_S)
    assert pole_for_gain(previous, slope) == pytest.approx(0.8)


USERS = {
    role: UiUser(Actor(id=index, username=role.value), role)
    for index, role in enumerate(Role, start=1)
}


def status(*, running: bool = True, phase: str | None = "angle_control") -> StationStatus:
    return StationStatus("station-a", 7, running, "armed", True, False, [], 10, phase, None)


def test_who_may_steer_and_when() -> None:
    fact = SessionFact(7, "researcher", (-0.2, 0.6))
    clinician, researcher = USERS[Role.CLINICIAN], USERS[Role.RESEARCHER]
    assert steering_refusal(status(), fact, clinician, paused=False) is None
    assert steering_refusal(status(), fact, researcher, paused=False) is None  # their own
    other = SessionFact(7, "someone", (-0.2, 0.6))
    assert steering_refusal(status(), other, researcher, paused=False) == (
        "session 7 was created by someone: watch only"
    )
    assert steering_refusal(status(), fact, USERS[Role.VIEWER], paused=False) == (
        "the viewer role watches only"
    )
    assert steering_refusal(status(phase="rest"), fact, clinician, paused=False) == (
        "session 7 runs rest, not angle control"
    )
    assert steering_refusal(status(running=False), fact, clinician, paused=False) == (
        "session 7 is not running"
    )
    assert steering_refusal(status(), fact, clinician, paused=True) == "session 7 is paused"
    assert steering_refusal(status(), None, clinician, paused=False) == (
        "no session on this station yet"
    )


def test_events_in_words_newest_first() -> None:
    fault = {
        "t_s": 12.3456, "kind": "fault", "message": "theta 0.9 rad",
        "data": {"fault": "angle_out_of_range"},
    }  # fmt: skip
    note = {"t_s": 3.0, "kind": "annotation", "message": "arm feels heavy", "data": {"by": "clin"}}
    assert event_words(fault) == (
        "**12.346 s** Fault: the angle left the subject's safe range — theta 0.9 rad"
    )
    assert event_words(note) == "**3.000 s** Note by clin — arm feels heavy"
    armed = {"t_s": 0.0, "kind": "arm_refused", "message": "no limits", "data": {}}
    assert event_words(armed) == "**0.000 s** Arm refused — no limits"
    log = event_log([fault, note, armed], shown=2)
    assert log.split("  \n") == [
        event_words(fault),
        event_words(note),
        "*… and 1 older events (in the session's export).*",
    ]
    assert event_log([]) == "*No events yet.*"


def test_a_note_must_be_storable_text() -> None:
    assert checked_note("  arm feels heavy \n") == "arm feels heavy"
    for bad in ("   ", "a\x00b", "x" * (MAX_NOTES_LENGTH + 1)):
        with pytest.raises(ParameterError) as refused:
            checked_note(bad)
        assert refused.value.field == "note"


def test_the_setpoints_source_in_words() -> None:
    assert setpoints_text(None, None) == "Setpoints: protocol"
    assert setpoints_text(0.1, 0.05) == "Setpoints: manual, θ_ref 0.100 rad, Tcc_d 0.050 rad/s²"
