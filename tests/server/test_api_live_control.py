"""Live control of a running session through the real app on a simulated station (virtual
clock): manual setpoints, λ-gain re-design and channel limits (``server.services.live_control``);
in process on SQLite and PostgreSQL, and once through a real uvicorn server on loopback.

Each PUT applies at the next tick boundary: on the virtual clock the request runs that one tick
itself (``Station.apply``), the test runs the others with ``Station.run_virtual``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy.engine import URL

from control_core.gain_tuning import design_gain_from_curve
from control_core.joint_angle import design_angle_controller
from control_core.lambda_control import pole_from_time_constant
from control_core.pipeline import DEFAULT_TRANSITION_DV_PER_TICK
from control_core.reference_shaping import NominalResponseShaper, OverrideMode
from server.runtime.runtime import ControlRuntime
from server.security import Role
from server.services.live import FIELDS
from tests.server.station_api import CALIBRATE, HOLD, StationApi, new_subject
from tests.server.uvicorn_station import live_station
from tests.waiting import wait_until

NAIVE_STEP = {
    "phases": [
        {
            "kind": "angle_control",
            "duration_s": 20.0,
            "reference": {"shape": "steps", "levels_rad": [0.0, 0.1], "step_duration_s": 3.99},
            "Tcc_d": 0.05,
        }
    ]
}
"""The same, with the reference jumping to 0.1 rad at protocol tick 111."""
CHANGE_AT = 110
"""Protocol ticks run before a live change (closed loop is established by then)."""
TARGET = 0.1
SETTLE = 200
"""Ticks after a change the comparison looks at (7.2 s: the response has settled)."""


def column(rows: np.ndarray, name: str) -> np.ndarray:
    return rows[:, FIELDS.index(name) - 1]


def largest_change(rows: np.ndarray, name: str) -> float:
    return float(np.abs(np.diff(column(rows, name))).max())


@pytest.fixture(scope="module")
def calibrated(api: StationApi) -> str:
    """A subject whose both muscles were calibrated and tuned by a session."""
    return api.calibrated_subject()


@pytest.fixture
def running(api: StationApi, calibrated: str) -> Iterator[int]:
    """A session holding 0 rad in angle control, CHANGE_AT ticks into its protocol; stopped
    afterwards if the test did not end it."""
    session_id = api.armed_and_started(calibrated, HOLD)
    api.station.run_virtual(max_ticks=CHANGE_AT)
    yield session_id
    api.end(session_id)


def runtime(api: StationApi) -> ControlRuntime:
    view = api.station.view
    assert view is not None
    return view.runtime


def test_a_manual_target_is_reached_along_the_nominal_response_without_a_stimulation_jump(
    api: StationApi, calibrated: str
) -> None:
    naive = api.armed_and_started(calibrated, NAIVE_STEP)
    api.station.run_virtual()
    assert api.wait_for_end(naive)["state"] == "finished"
    stepped = api.recording(naive)

    manual = api.armed_and_started(calibrated, HOLD)
    api.station.run_virtual(max_ticks=CHANGE_AT)
    body = {"mode": "manual", "theta_ref_rad": TARGET}
    held = api.ok(api.put(f"/sessions/{manual}/setpoints", Role.CLINICIAN, body))
    assert held["mode"] == "manual"
    assert (held["theta_ref_rad"], held["Tcc_d"]) == (TARGET, 0.05)  # Tcc_d kept
    assert held["safe_angle_range_rad"][0] < TARGET < held["safe_angle_range_rad"][1]
    api.station.run_virtual(max_ticks=SETTLE - 1)
    back = api.ok(api.put(f"/sessions/{manual}/setpoints", Role.RESEARCHER, {"mode": "protocol"}))
    assert (back["mode"], back["theta_ref_rad"]) == ("protocol", None)
    api.station.run_virtual()
    assert api.wait_for_end(manual)["state"] == "finished"
    shaped = api.recording(manual)

    # The change applied at the tick after the arm, the start and CHANGE_AT protocol ticks.
    change = 2 + CHANGE_AT
    naive_window = stepped[change - 1 : change + SETTLE]
    manual_window = shaped[change - 1 : change + SETTLE]
    assert column(naive_window, "theta_ref")[1] == TARGET  # the naive step, at the same tick
    reference = column(manual_window, "theta_ref")
    assert reference[0] == 0.0
    # The reference follows the nominal response of the step: 4.6 % of it per tick at most.
    parameters = runtime(api).tick.pipeline.config.parameters
    per_tick = NominalResponseShaper.for_design(
        design_angle_controller(parameters.plant, parameters.controller)
    )
    expected = [per_tick.step(TARGET) for _ in range(SETTLE)]
    np.testing.assert_allclose(reference[1:], expected, rtol=1e-9)
    assert largest_change(manual_window, "theta_ref") <= 0.0457 * TARGET
    assert abs(column(manual_window, "theta")[-1] - TARGET) < 0.005  # the arm got there
    # Stimulation never moves faster than the pipeline's transition slew (0.02 of v per tick);
    # the naive step moves it six times that and runs into the channel's pulse-width slew.
    for rows, dv_bound in ((manual_window, DEFAULT_TRANSITION_DV_PER_TICK), (naive_window, None)):
        dv = max(largest_change(rows, "v1"), largest_change(rows, "v2"))
        if dv_bound is not None:
            assert dv < dv_bound, dv
        else:
            assert dv > 5 * DEFAULT_TRANSITION_DV_PER_TICK, dv
    assert largest_change(manual_window, "stim_pulse_width_us1") <= 10.0
    assert largest_change(naive_window, "stim_pulse_width_us1") >= 50.0  # the slew limit
    assert column(manual_window, "guard_limited1").max() == 0.0
    assert largest_change(manual_window, "r_lambda1") < 0.15
    assert largest_change(naive_window, "r_lambda1") > 0.9
    assert largest_change(manual_window, "Td") < largest_change(naive_window, "Td") / 2

    # Back to the protocol: the reference returns to its 0 rad as smoothly, then exactly, and
    # the protocol continued where it waited (it ran SETTLE ticks longer).
    after = shaped[change + SETTLE - 1 :]
    assert largest_change(after[: SETTLE + 1], "theta_ref") <= 0.0457 * TARGET
    assert max(largest_change(after, "v1"), largest_change(after, "v2")) < 0.02
    assert column(after, "theta_ref")[-50:].tolist() == [0.0] * 50
    assert len(shaped) == len(stepped) + SETTLE
    kinds = [e["kind"] for e in api.ok(api.get(f"/sessions/{manual}/events"))]
    assert kinds.count("setpoints_manual") == 1
    assert kinds.count("setpoints_protocol") == 1
    audited = [(e["action"], e["actor"], e["after"]) for e in api.audit(manual)]
    setpoints = [
        (actor, after["mode"]) for action, actor, after in audited if action == "session.setpoints"
    ]
    assert setpoints == [("clin", "manual"), ("res", "protocol")]


def test_bad_setpoints_are_refused_naming_the_field_or_state_and_change_nothing(
    api: StationApi, calibrated: str
) -> None:
    created = api.session(calibrated, HOLD)
    body = {"mode": "manual", "theta_ref_rad": 0.05}
    refused = api.put(f"/sessions/{created}/setpoints", Role.CLINICIAN, body)
    assert refused.status_code == 409
    assert "is created; this needs it running" in refused.json()["detail"]
    api.ok(api.post(f"/sessions/{created}/stop", Role.CLINICIAN))

    rest_first = {"phases": [{"kind": "rest", "duration_s": 2.0}, *HOLD["phases"]]}
    session_id = api.armed_and_started(calibrated, rest_first)
    api.station.run_virtual(max_ticks=10)
    in_rest = api.put(f"/sessions/{session_id}/setpoints", Role.CLINICIAN, body)
    assert in_rest.status_code == 409
    assert "need a running angle control; the pipeline is in rest" in in_rest.json()["detail"]
    api.station.run_virtual(max_ticks=100)  # into angle control
    low, high = runtime(api).supervisor.config.angle_range_rad
    for bad, field, words in (
        ({"mode": "manual", "theta_ref_rad": high}, "theta_ref_rad", f"{low:g} .. {high:g} rad"),
        ({"mode": "manual", "theta_ref_rad": "0.1"}, "theta_ref_rad", "valid number"),
        ({"mode": "manual", "Tcc_d": -0.1}, "Tcc_d", "greater than or equal to 0"),
        ({"mode": "protocol", "theta_ref_rad": 0.1}, "theta_ref_rad", "Extra inputs"),
        ({"mode": "hold"}, "mode", "does not match any of the expected tags"),
    ):
        response = api.put(f"/sessions/{session_id}/setpoints", Role.CLINICIAN, bad)
        assert response.status_code == 422, bad
        detail = response.json()["detail"][0]
        assert field in detail["loc"] or field == "mode", detail
        assert words in detail["msg"], detail
        assert runtime(api).setpoint_override.mode is OverrideMode.PROTOCOL
    events = [e["kind"] for e in api.ok(api.get(f"/sessions/{session_id}/events"))]
    assert "setpoints_manual" not in events
    api.ok(api.post(f"/sessions/{session_id}/stop", Role.CLINICIAN))


def _slope_gain(api: StationApi, muscle: int, **target: float) -> float:
    """kg = (1 − p)/rc′(v_op), computed here from the running pipeline's curve."""
    config = runtime(api).tick.pipeline.config
    curve = config.muscle(muscle).recruitment_curve
    assert curve is not None
    lam = config.muscle(muscle).gain_tuning.lambda_operating
    slope = curve.slope(curve.inverse(lam))
    pole = target.get("pole")
    if pole is None:
        pole = pole_from_time_constant(target["time_constant_s"], config.parameters.plant.Ta)
    design = design_gain_from_curve(curve, lambda_operating=lam, **target)  # type: ignore[arg-type]
    assert design.gain == pytest.approx((1.0 - pole) / slope, rel=1e-12)
    return (1.0 - pole) / slope


def test_tuning_redesigns_the_gain_from_the_recruitment_slope_and_saves_a_version(
    api: StationApi, calibrated: str, running: int
) -> None:
    before = runtime(api).tick.pipeline.config.muscle(1).lambda_gain
    expected = _slope_gain(api, 1, pole=0.5)
    tuned = api.ok(
        api.put(f"/sessions/{running}/tuning", Role.CLINICIAN, {"muscle": 1, "pole": 0.5})
    )
    assert tuned["gain"] == pytest.approx(expected, rel=1e-12)
    assert (tuned["pole"], tuned["previous_gain"]) == (pytest.approx(0.5), before)
    assert tuned["calibration_version"] is None
    assert runtime(api).tick.pipeline.config.muscle(1).lambda_gain == tuned["gain"]
    api.station.run_virtual(max_ticks=3)
    latest = runtime(api).ring.latest()
    assert latest is not None
    assert latest["lambda_gain1"] == tuned["gain"]
    assert latest["closed_loop"] == 1.0  # bumpless: the loop kept running

    versions = {
        c["muscle"]: c["version"] for c in api.ok(api.get(f"/subjects/{calibrated}/calibrations"))
    }
    expected = _slope_gain(api, 2, time_constant_s=0.2)
    body = {"muscle": 2, "time_constant_s": 0.2, "save": True}
    saved = api.ok(api.put(f"/sessions/{running}/tuning", Role.RESEARCHER, body))
    assert saved["gain"] == pytest.approx(expected, rel=1e-12)
    assert saved["time_constant_s"] == pytest.approx(0.2)
    assert saved["calibration_version"] == versions["posterior_deltoid"] + 1
    stored = {c["muscle"]: c for c in api.ok(api.get(f"/subjects/{calibrated}/calibrations"))}
    assert stored["posterior_deltoid"]["version"] == saved["calibration_version"]
    assert stored["posterior_deltoid"]["values"]["controller"]["gain"] == saved["gain"]
    assert stored["posterior_deltoid"]["raw_data"]["source_session_id"] == running
    assert stored["anterior_deltoid"]["version"] == versions["anterior_deltoid"]  # not saved

    for bad, field in (
        ({"muscle": 3, "pole": 0.5}, "muscle"),
        ({"muscle": 1, "pole": 1.0}, "pole"),
        ({"muscle": 1, "time_constant_s": "0.2"}, "time_constant_s"),
        ({"muscle": 1, "pole": 0.5, "save": "yes"}, "save"),
    ):
        response = api.put(f"/sessions/{running}/tuning", Role.CLINICIAN, bad)
        assert response.status_code == 422, bad
        assert field in response.json()["detail"][0]["loc"]
    both = api.put(
        f"/sessions/{running}/tuning",
        Role.CLINICIAN,
        {"muscle": 1, "pole": 0.5, "time_constant_s": 0.2},
    )
    assert both.status_code == 422
    assert "exactly one of pole and time_constant_s" in both.text
    assert runtime(api).tick.pipeline.config.muscle(1).lambda_gain == tuned["gain"]
    actions = [e["action"] for e in api.audit(running)]
    assert actions.count("session.tuning") == 2


def test_limits_are_lowered_at_once_and_raised_only_with_a_confirmation(
    api: StationApi, running: int
) -> None:
    untouched = runtime(api).supervisor.guard.channels[2]
    lowered = api.ok(
        api.put(
            f"/sessions/{running}/limits",
            Role.CLINICIAN,
            {"channel": 1, "max_pulse_width_us": 150.0},
        )
    )
    assert (lowered["limits"]["max_pulse_width_us"], lowered["raised"]) == (150.0, [])
    assert lowered["limits"]["max_current_mA"] == 25.0  # the others kept
    # Applied at the tick the request ran: the pulses of that tick are within it already.
    latest = runtime(api).ring.latest()
    assert latest is not None
    assert latest["stim_pulse_width_us1"] <= 150.0
    assert runtime(api).supervisor.guard.channels[1].max_pulse_width_us == 150.0
    api.station.run_virtual(max_ticks=20)
    latest = runtime(api).ring.latest()
    assert latest is not None
    assert latest["stim_pulse_width_us1"] <= 150.0

    raise_body = {"channel": 1, "max_pulse_width_us": 400.0}
    refused = api.put(f"/sessions/{running}/limits", Role.CLINICIAN, raise_body)
    assert refused.status_code == 409
    assert (
        'raising max_pulse_width_us of channel 1 needs "confirm": true' in refused.json()["detail"]
    )
    assert runtime(api).supervisor.guard.channels[1].max_pulse_width_us == 150.0
    raised = api.ok(
        api.put(f"/sessions/{running}/limits", Role.CLINICIAN, {**raise_body, "confirm": True})
    )
    assert raised["raised"] == ["max_pulse_width_us"]
    assert runtime(api).supervisor.guard.channels[1].max_pulse_width_us == 400.0

    # Limits under which the stimulator could never pulse are refused by the supervisor.
    never = api.put(
        f"/sessions/{running}/limits", Role.CLINICIAN, {"channel": 1, "max_current_mA": 0.01}
    )
    assert never.status_code == 409
    assert "limits refused" in never.json()["detail"]
    for bad in (
        {"channel": 3, "max_current_mA": 10.0},
        {"channel": 1, "max_current_mA": "10"},
        {"channel": 1, "max_current_mA": True},
        {"channel": 1},
    ):
        assert api.put(f"/sessions/{running}/limits", Role.CLINICIAN, bad).status_code == 422, bad
    assert runtime(api).supervisor.guard.channels[1].max_pulse_width_us == 400.0
    assert runtime(api).supervisor.guard.channels[2] == untouched
    for role in (Role.RESEARCHER, Role.VIEWER):
        response = api.put(
            f"/sessions/{running}/limits", role, {"channel": 1, "max_current_mA": 5.0}
        )
        assert response.status_code == 403, role
    assert runtime(api).supervisor.guard.channels[1].max_current_mA == 25.0
    actions = [e["action"] for e in api.audit(running)]
    assert actions.count("session.limits") == 2
    assert actions.count("safety.limits_changed") == 2


def test_a_researcher_steers_only_sessions_they_created_and_a_viewer_none(
    api: StationApi, calibrated: str
) -> None:
    body = {"subject_code": calibrated, "protocol": HOLD}
    session_id = api.ok(api.post("/sessions", Role.CLINICIAN, body), 201)["id"]
    api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))
    api.ok(api.post(f"/sessions/{session_id}/start", Role.CLINICIAN))
    api.station.run_virtual(max_ticks=CHANGE_AT)
    manual = {"mode": "manual", "theta_ref_rad": 0.05}
    tuning = {"muscle": 1, "pole": 0.6}
    for role in (Role.RESEARCHER, Role.VIEWER):
        for path, request in (("setpoints", manual), ("tuning", tuning)):
            response = api.put(f"/sessions/{session_id}/{path}", role, request)
            assert response.status_code == 403, (role, path)
    assert (
        "only set the setpoints of a session they created"
        in api.put(f"/sessions/{session_id}/setpoints", Role.RESEARCHER, manual).json()["detail"]
    )
    assert runtime(api).setpoint_override.mode is OverrideMode.PROTOCOL
    api.ok(api.put(f"/sessions/{session_id}/setpoints", Role.CLINICIAN, manual))
    api.ok(api.post(f"/sessions/{session_id}/stop", Role.CLINICIAN))

    own = api.armed_and_started(calibrated, HOLD)  # created by the researcher
    api.station.run_virtual(max_ticks=CHANGE_AT)
    assert (
        api.ok(api.put(f"/sessions/{own}/setpoints", Role.RESEARCHER, manual))["mode"] == "manual"
    )
    api.ok(api.put(f"/sessions/{own}/tuning", Role.RESEARCHER, tuning))
    api.ok(api.post(f"/sessions/{own}/stop", Role.CLINICIAN))


def test_live_control_over_real_http(tmp_path: Path) -> None:
    url = URL.create("sqlite", database=str(tmp_path / "fes.sqlite3"))
    with live_station(url, tmp_path / "data") as live:
        api = live.api
        code = new_subject(api)
        body = {"subject_code": code, "protocol": CALIBRATE}
        calibration = api.ok(api.post("/sessions", Role.RESEARCHER, body), 201)["id"]
        api.ok(api.post(f"/sessions/{calibration}/arm", Role.CLINICIAN))
        api.ok(api.post(f"/sessions/{calibration}/start", Role.RESEARCHER))
        live.station.run_virtual()
        wait_until(
            lambda: api.ok(api.get(f"/sessions/{calibration}"))["ended_at"] is not None,
            what="the calibration session to end",
        )
        body = {"subject_code": code, "protocol": HOLD}
        session_id = api.ok(api.post("/sessions", Role.RESEARCHER, body), 201)["id"]
        api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))
        api.ok(api.post(f"/sessions/{session_id}/start", Role.RESEARCHER))
        live.station.run_virtual(max_ticks=CHANGE_AT)

        manual = {"mode": "manual", "theta_ref_rad": TARGET, "Tcc_d": 0.08}
        assert api.put(f"/sessions/{session_id}/setpoints", Role.VIEWER, manual).status_code == 403
        held = api.ok(api.put(f"/sessions/{session_id}/setpoints", Role.RESEARCHER, manual))
        assert (held["mode"], held["theta_ref_rad"], held["Tcc_d"]) == ("manual", TARGET, 0.08)
        live.station.run_virtual(max_ticks=SETTLE)
        latest = live.runtime.ring.latest()
        assert latest is not None
        assert latest["theta_ref"] == pytest.approx(TARGET, abs=1e-4)
        assert latest["Tcc_d"] == pytest.approx(0.08, abs=1e-4)

        lower = {"channel": 2, "max_current_mA": 15.0}
        assert api.put(f"/sessions/{session_id}/limits", Role.RESEARCHER, lower).status_code == 403
        lowered = api.ok(api.put(f"/sessions/{session_id}/limits", Role.CLINICIAN, lower))
        assert lowered["limits"]["max_current_mA"] == 15.0
        assert live.runtime.supervisor.guard.channels[2].max_current_mA == 15.0
        tuned = api.ok(
            api.put(f"/sessions/{session_id}/tuning", Role.CLINICIAN, {"muscle": 1, "pole": 0.7})
        )
        assert live.runtime.tick.pipeline.config.muscle(1).lambda_gain == tuned["gain"]
        api.ok(api.post(f"/sessions/{session_id}/stop", Role.CLINICIAN))
        actions = [entry["actor"] for entry in live.audit("session.setpoints")]
        assert actions == ["res"]
