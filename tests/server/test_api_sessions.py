"""Sessions through the real app (lifespan included) on a simulated station, virtual clock.

Every step is a REST call but one: the ticks. The station runs on the virtual clock and the
test runs them with ``Station.run_virtual`` (no endpoint does that), so each run is
deterministic and as fast as the pipeline. On SQLite and PostgreSQL.
"""

from __future__ import annotations

import json
import math
import threading
import uuid
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from starlette.websockets import WebSocketDisconnect

from devices.interfaces import DeviceError
from server.db.recording import read_emg
from server.safety.supervisor import LimitsRefused
from server.security import Role
from server.services.live import FIELDS
from tests.server.json_values import JSON_VALUES
from tests.server.postgres import TemporaryPostgres
from tests.server.station_api import (
    DEADLINE_S,
    NOMINAL,
    PROTOCOL,
    SETUP,
    StationApi,
    station_api,
)
from tests.waiting import wait_until

CONTROL_ONLY = {"phases": [PROTOCOL["phases"][3]]}


class LiveReader:
    """Reads the live WebSocket on its own thread until the session's runtime stopped."""

    def __init__(self, api: StationApi, *, token_in_query: bool) -> None:
        self.api = api
        self.token_in_query = token_in_query
        self.messages: list[dict[str, Any]] = []
        self.session_id: int | None = None
        self.done = threading.Event()
        self.connected = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        token = self.api.tokens[Role.VIEWER]
        path = f"/api/v1/live?token={token}" if self.token_in_query else "/api/v1/live"
        try:
            with self.api.client.websocket_connect(path) as socket:
                if not self.token_in_query:
                    socket.send_json({"token": token})
                self.messages.append(socket.receive_json())
                self.connected.set()
                while True:
                    message = socket.receive_json()
                    self.messages.append(message)
                    if (
                        message["type"] == "status"
                        and message["session_id"] == self.session_id
                        and not message["running"]
                    ):
                        return  # every tick of the session was sent before this
        except BaseException as error:
            self.error = error
        finally:
            self.connected.set()
            self.done.set()

    def rows(self, session_id: int) -> list[list[float | None]]:
        return [
            row
            for m in self.messages
            if m["type"] == "ticks" and m["session_id"] == session_id
            for row in m["rows"]
        ]


def test_a_scripted_protocol_calibrates_then_controls_and_streams_what_it_records(
    api: StationApi,
) -> None:
    code = api.subject()
    readers = [LiveReader(api, token_in_query=True), LiveReader(api, token_in_query=False)]
    for reader in readers:
        reader.thread.start()
        assert reader.connected.wait(DEADLINE_S)
        assert reader.error is None
        assert reader.messages[0]["fields"] == list(FIELDS)
    session_id = api.session(code)
    for reader in readers:
        reader.session_id = session_id
    created = api.ok(api.get(f"/sessions/{session_id}"))
    snapshot = created["parameter_snapshot"]
    assert created["state"] == "created"
    assert snapshot["identification"]["parameters"] == NOMINAL
    assert snapshot["calibrations"]["1"] == {
        "muscle": "anterior_deltoid", "channel": 1, "version": None, "values": None
    }  # fmt: skip
    assert snapshot["limits"]["2"]["max_current_mA"] == 25.0
    assert api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))["state"] == "armed"
    assert api.ok(api.post(f"/sessions/{session_id}/start", Role.RESEARCHER))["state"] == "running"

    ticks = api.station.run_virtual()
    session = api.wait_for_end(session_id)
    assert (session["state"], session["end_reason"]) == ("finished", "the protocol completed")
    for reader in readers:
        reader.thread.join(DEADLINE_S)
        assert reader.done.is_set()
        assert reader.error is None

    stored = api.recording(session_id)
    # The arm and the start applied at one tick each; then the protocol's ticks.
    assert len(stored) == ticks + 2
    phases = stored[:, FIELDS.index("phase") - 1]
    assert {1.0, 3.0} <= set(phases)  # λ-range calibration, then angle control
    assert stored[:, FIELDS.index("stim_current_mA1") - 1].max() > 0.0
    for reader in readers:
        streamed = reader.rows(session_id)
        assert len(streamed) >= len(stored) // 3 // 2  # at most stale rows were dropped
        for row in streamed:
            assert row[0] is not None  # the sequence number is always set
            seq = int(row[0])
            assert seq % 3 == 0
            expected = [None if not np.isfinite(x) else float(x) for x in stored[seq]]
            assert row[1:] == expected, seq

    # The calibration results are the subject's new active calibrations, per muscle, stored
    # as each phase finished: v1 after the λ-range calibration, v2 after the gain tuning …
    calibrations = {c["muscle"]: c for c in api.ok(api.get(f"/subjects/{code}/calibrations"))}
    assert set(calibrations) == {"anterior_deltoid", "posterior_deltoid"}
    for calibration in calibrations.values():
        assert calibration["version"] == 2
        assert calibration["raw_data"]["source_session_id"] == session_id
        assert calibration["values"]["lambda_max"] > calibration["values"]["lambda_base"]
        assert calibration["values"]["controller"]["gain"] > 0.0
    # … and the next session starts from them: angle control at once, no calibration.
    second = api.armed_and_started(code, CONTROL_ONLY)
    snapshot = api.ok(api.get(f"/sessions/{second}"))["parameter_snapshot"]
    assert snapshot["calibrations"]["2"]["version"] == 2
    api.station.run_virtual()
    assert api.wait_for_end(second)["state"] == "finished"
    control = api.recording(second)
    assert control[:, FIELDS.index("closed_loop") - 1].max() == 1.0

    kinds = [e["kind"] for e in api.ok(api.get(f"/sessions/{session_id}/events"))]
    for kind in ("armed", "protocol_loaded", "protocol_ended", "disarmed", "runtime_stopped"):
        assert kind in kinds
    actions = [(e["action"], e["actor"]) for e in api.audit(session_id)]
    assert ("safety.armed", "clin") in actions
    assert ("session.finished", "system") in actions
    assert api.ok(api.get("/health", Role.VIEWER))["runtime_timing"]["ticks"] > 0


def _fault_ticks(stored: np.ndarray, tick: int) -> np.ndarray:
    """The sent currents and armed flags of every tick after ``tick``."""
    after = stored[tick + 1 :]
    columns = [FIELDS.index(name) - 1 for name in ("stim_current_mA1", "stim_current_mA2", "armed")]
    return after[:, columns]


def test_each_calibration_is_stored_when_its_phase_ends_not_at_the_session_end(
    api: StationApi,
) -> None:
    """A session stopped (or crashed) right after the λ-range calibrations keeps them."""
    code = api.subject()
    session_id = api.armed_and_started(code)
    view = api.station.view
    assert view is not None
    applied = view.runtime.applied_results
    ticks = 0
    while len(applied) < 2:  # both muscles' λ-range results applied, nothing after them
        assert api.station.run_virtual(max_ticks=1) == 1
        ticks += 1
        assert ticks < 1000, "no calibration result within 1000 ticks"
    assert [(a.muscle, a.procedure) for a in applied] == [(1, "lambda_range"), (2, "lambda_range")]

    def stored() -> dict[str, dict[str, Any]]:
        rows = api.ok(api.get(f"/subjects/{code}/calibrations"))
        return {row["muscle"]: row for row in rows}

    # Stored by the session's monitor while the session still runs: a crash now loses nothing.
    wait_until(lambda: len(stored()) == 2, DEADLINE_S, what="both calibrations stored")
    assert api.ok(api.get(f"/sessions/{session_id}"))["state"] == "running"
    for row in stored().values():
        assert row["version"] == 1
        assert row["raw_data"]["source_session_id"] == session_id
        assert row["values"]["lambda_max"] > row["values"]["lambda_base"]
        assert row["values"]["curve"]["saturation"] > row["values"]["curve"]["threshold"]
        assert "controller" not in row["values"]  # the tuning has not run
    # Stopping now adds nothing: the end stores only what no phase stored yet.
    assert api.ok(api.post(f"/sessions/{session_id}/stop", Role.CLINICIAN))["state"] == "finished"
    assert {row["version"] for row in stored().values()} == {1}


def test_an_emergency_stop_reaches_the_stimulator_at_once_and_is_recorded(api: StationApi) -> None:
    session_id = api.armed_and_started(api.subject())
    api.station.run_virtual(max_ticks=100)
    spy = api.wiring.stimulator
    assert spy is not None
    calls = len(spy.calls)
    stopped = api.ok(api.post(f"/sessions/{session_id}/emergency-stop", Role.VIEWER))
    assert stopped == {
        "stopped": True,
        "station_id": "station-a",
        "session_id": session_id,
        "state": "faulted",
        "detail": f"stimulation latched off; session {session_id} ends aborted",
    }
    assert "emergency_stop" in spy.calls[calls:]
    assert "update" not in spy.calls[calls:]
    session = api.wait_for_end(session_id)
    assert (session["state"], session["end_reason"]) == ("aborted", "emergency stop by view")
    stored = api.recording(session_id)
    assert len(stored) == 102
    assert stored[:, FIELDS.index("stim_current_mA1") - 1].max() > 0.0
    events = api.ok(api.get(f"/sessions/{session_id}/events"))
    faults = [e["data"]["fault"] for e in events if e["kind"] == "fault"]
    # The runtime's stop afterwards latches again but is no second alarm: nothing was armed.
    assert faults == ["emergency_stop"]
    audit = api.audit(session_id)
    pressed = [e for e in audit if e["action"] == "emergency_stop"]
    assert [(e["actor"], e["after"]["source"]) for e in pressed] == [
        ("view", f"POST /sessions/{session_id}/emergency-stop")
    ]
    actions = [(e["action"], e["actor"]) for e in audit]
    assert ("safety.fault", "view") in actions
    assert "session.aborted" in [action for action, _ in actions]
    # Pressed again, on an ended session: never refused, and audited on the station.
    again = api.ok(api.post(f"/sessions/{session_id}/emergency-stop", Role.VIEWER))
    assert (again["stopped"], again["session_id"]) == (True, None)
    assert again["detail"] == (
        f"no running session had id {session_id}; stimulation latched off; no session was running"
    )


def test_an_emergency_stop_naming_another_session_still_stops_the_running_one(
    api: StationApi,
) -> None:
    session_id = api.armed_and_started(api.subject())
    api.station.run_virtual(max_ticks=50)
    stopped = api.ok(api.post("/sessions/999999/emergency-stop", Role.RESEARCHER))
    assert (stopped["session_id"], stopped["state"]) == (session_id, "faulted")
    assert stopped["detail"] == (
        f"no running session had id 999999; stimulation latched off; session {session_id} ends "
        "aborted"
    )
    session = api.wait_for_end(session_id)
    assert (session["state"], session["end_reason"]) == ("aborted", "emergency stop by res")
    [pressed] = [e for e in api.audit(session_id) if e["action"] == "emergency_stop"]
    assert pressed["actor"] == "res"
    assert pressed["after"] == {
        "source": "POST /sessions/999999/emergency-stop",
        "requested_session_id": 999999,
        "session_id": session_id,
        "state": "faulted",
        "detail": stopped["detail"],
    }


def test_a_device_error_latches_stimulation_off_within_the_tick(api: StationApi) -> None:
    session_id = api.armed_and_started(api.subject())
    api.station.run_virtual(max_ticks=60)
    spy = api.wiring.stimulator
    assert spy is not None
    spy.fail_update = DeviceError("stimulator link lost")
    try:
        api.station.run_virtual(max_ticks=20)
    finally:
        spy.fail_update = None
    session = api.wait_for_end(session_id)
    assert session["state"] == "aborted"
    assert "stimulator_error" in session["end_reason"]
    stored = api.recording(session_id)
    fault_tick = 2 + 60  # arm, start, 60 ticks: the next one's update raised
    assert stored[fault_tick, FIELDS.index("fault") - 1] > 0.0
    assert not _fault_ticks(stored, fault_tick).any()
    events = api.ok(api.get(f"/sessions/{session_id}/events"))
    assert any(e["kind"] == "fault" and e["data"]["tick"] == fault_tick for e in events)
    actions = [(e["action"], e["actor"]) for e in api.audit(session_id)]
    assert ("safety.fault", "system") in actions
    assert ("safety.stimulator_stopped", "system") in actions


class TickFailure(RuntimeError):
    """A bug in the tick, injected."""


def test_a_failing_tick_latches_stimulation_off_and_ends_the_session(
    api: StationApi, monkeypatch: pytest.MonkeyPatch
) -> None:
    session_id = api.armed_and_started(api.subject())
    api.station.run_virtual(max_ticks=60)
    runtime = api.station.view.runtime
    spy = api.wiring.stimulator
    assert spy is not None
    updates = spy.calls.count("update")

    def failing_step(*args: object, **kwargs: object) -> None:
        raise TickFailure("injected: the pipeline raised")

    monkeypatch.setattr(runtime.tick.pipeline, "step", failing_step)
    with pytest.raises(TickFailure):
        api.station.run_virtual(max_ticks=5)
    # The failing tick sent nothing, and the stimulator was stopped on the way out.
    assert spy.calls.count("update") == updates
    assert spy.calls[-1] in ("stop", "emergency_stop")
    session = api.wait_for_end(session_id)
    assert session["state"] == "aborted"
    assert "runtime_error" in session["end_reason"]
    stored = api.recording(session_id)
    assert stored[:, FIELDS.index("stim_current_mA1") - 1].max() > 0.0  # it was stimulating
    assert not _fault_ticks(stored, len(stored) - 1).any()
    events = api.ok(api.get(f"/sessions/{session_id}/events"))
    assert [e["data"]["fault"] for e in events if e["kind"] == "fault"][:1] == ["runtime_error"]
    audited = [e["after"]["fault"] for e in api.audit(session_id) if e["action"] == "safety.fault"]
    assert "runtime_error" in audited


HEARTBEAT_S = 0.5
"""The remote script's heartbeat timeout: 13.9 periods of 36 ms (not a whole number of ticks,
so the fault tick does not hinge on rounding)."""


class NoDatabase:
    """A session factory that fails: the heartbeat's accepted path must not need one."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the heartbeat touched the database")

    begin = __call__


def test_a_lost_heartbeat_latches_stimulation_off_within_a_tick(api: StationApi) -> None:
    code = api.subject()
    body = {"subject_code": code, "protocol": PROTOCOL, "heartbeat_timeout_s": HEARTBEAT_S}
    session_id = api.ok(api.post("/sessions", Role.RESEARCHER, body), 201)["id"]
    snapshot = api.ok(api.get(f"/sessions/{session_id}"))["parameter_snapshot"]
    assert snapshot["heartbeat_timeout_s"] == HEARTBEAT_S
    assert snapshot["supervisor"]["heartbeat_timeout_s"] == HEARTBEAT_S
    response = api.post(f"/sessions/{session_id}/heartbeat", Role.RESEARCHER)
    assert response.status_code == 409
    assert "created" in response.json()["detail"]
    api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))
    api.ok(api.post(f"/sessions/{session_id}/start", Role.RESEARCHER))
    runtime = api.station.view.runtime
    assert runtime.supervisor.config.heartbeat_timeout_s == HEARTBEAT_S
    period_s = runtime.options.period_s
    spy = api.wiring.stimulator
    assert spy is not None

    # The script beats every 10 ticks (0.36 s < 0.5 s): stimulation goes on, for 80 ticks.
    service = api.app.state.sessions
    for beat in range(8):
        assert api.station.run_virtual(max_ticks=10) == 10
        role = Role.RESEARCHER if beat % 2 else Role.CLINICIAN  # both may run protocols
        factory, service.session_factory = service.session_factory, NoDatabase()
        try:
            answer = api.ok(api.post(f"/sessions/{session_id}/heartbeat", role))
        finally:
            service.session_factory = factory
        assert answer == {
            "session_id": session_id, "state": "running", "heartbeat_timeout_s": HEARTBEAT_S
        }  # fmt: skip
    assert runtime.supervisor.armed
    last_beat = runtime.ticks  # the beat came at the wake-up of tick last_beat - 1
    assert last_beat == 2 + 80

    # The script goes silent: the first tick that wakes more than 0.5 s after the last beat
    # latches in its begin_tick, before it computes, so its pulses are already zero.
    updates = spy.calls.count("update")
    assert api.station.run_virtual(max_ticks=30) == 30
    silent_ticks = math.floor(HEARTBEAT_S / period_s)  # 13 ticks still within the timeout
    fault_tick = last_beat + silent_ticks
    assert spy.calls.count("update") - updates == silent_ticks  # nothing sent from the fault on
    latency_s = (fault_tick + 1 - last_beat) * period_s  # from the last beat to the fault tick
    assert HEARTBEAT_S < latency_s <= HEARTBEAT_S + period_s

    session = api.wait_for_end(session_id)
    assert session["state"] == "aborted"
    assert "heartbeat_lost" in session["end_reason"]
    stored = api.recording(session_id)
    fault = stored[:, FIELDS.index("fault") - 1]
    assert not fault[:fault_tick].any()
    assert fault[fault_tick] > 0.0
    currents = stored[:, [FIELDS.index(f"stim_current_mA{m}") - 1 for m in (1, 2)]]
    assert currents[last_beat:fault_tick].max() > 0.0  # it stimulated until the fault …
    assert not _fault_ticks(stored, fault_tick - 1).any()  # … and not from the fault tick on
    events = api.ok(api.get(f"/sessions/{session_id}/events"))
    lost = [e for e in events if e["kind"] == "fault" and e["data"]["fault"] == "heartbeat_lost"]
    assert [e["data"]["tick"] for e in lost] == [fault_tick]
    audited = [
        e
        for e in api.audit(session_id)
        if e["action"] == "safety.fault" and e["after"]["fault"] == "heartbeat_lost"
    ]
    assert [(e["actor"], e["after"]["tick"]) for e in audited] == [("system", fault_tick)]

    # Nothing revives it: a late heartbeat is refused, and this session cannot be re-armed;
    # stimulating again takes a new session armed by a clinician.
    updates = spy.calls.count("update")
    for path, role in (("heartbeat", Role.RESEARCHER), ("arm", Role.CLINICIAN)):
        response = api.post(f"/sessions/{session_id}/{path}", role)
        assert response.status_code == 409
        assert "aborted" in response.json()["detail"]
    assert api.station.run_virtual(max_ticks=10) == 0
    assert spy.calls.count("update") == updates


def test_a_heartbeat_needs_an_armed_or_running_session(api: StationApi) -> None:
    assert api.post("/sessions/999999/heartbeat", Role.RESEARCHER).status_code == 404
    session_id = api.armed_and_started(api.subject(), CONTROL_ONLY)
    snapshot = api.ok(api.get(f"/sessions/{session_id}"))["parameter_snapshot"]
    assert snapshot["heartbeat_timeout_s"] is None
    # Without a timeout nothing needs a heartbeat (100 silent ticks), but one is accepted.
    api.station.run_virtual(max_ticks=100)
    beat = api.ok(api.post(f"/sessions/{session_id}/heartbeat", Role.RESEARCHER))
    assert (beat["state"], beat["heartbeat_timeout_s"]) == ("running", None)
    assert api.post(f"/sessions/{session_id}/heartbeat", Role.VIEWER).status_code == 403
    api.ok(api.post(f"/sessions/{session_id}/pause", Role.RESEARCHER))
    response = api.post(f"/sessions/{session_id}/heartbeat", Role.RESEARCHER)
    assert response.status_code == 409
    assert "paused" in response.json()["detail"]
    api.ok(api.post(f"/sessions/{session_id}/stop", Role.RESEARCHER))
    response = api.post(f"/sessions/{session_id}/heartbeat", Role.RESEARCHER)
    assert response.status_code == 409
    assert "finished" in response.json()["detail"]


def test_pause_disarms_and_resume_rearms_from_zero(api: StationApi) -> None:
    session_id = api.armed_and_started(api.subject(), CONTROL_ONLY)
    api.station.run_virtual(max_ticks=30)
    paused = api.ok(api.post(f"/sessions/{session_id}/pause", Role.RESEARCHER))
    assert paused["state"] == "paused"
    # A researcher may not re-arm; a clinician resumes.
    assert api.post(f"/sessions/{session_id}/resume", Role.RESEARCHER).status_code == 403
    api.station.run_virtual(max_ticks=10)
    assert api.ok(api.post(f"/sessions/{session_id}/resume", Role.CLINICIAN))["state"] == "running"
    statistics = api.ok(api.get(f"/sessions/{session_id}/live-statistics"))
    assert statistics["state"] == "running"
    assert statistics["supervisor"] == "armed"
    note = api.ok(
        api.post(f"/sessions/{session_id}/annotations", Role.RESEARCHER, {"note": "ok"}), 201
    )
    assert note["kind"] == "annotation"
    assert note["t_s"] > 0.0
    stopped = api.ok(api.post(f"/sessions/{session_id}/stop", Role.RESEARCHER))
    assert (stopped["state"], stopped["end_reason"]) == ("finished", "stopped by res")
    stored = api.recording(session_id)
    armed = stored[:, FIELDS.index("armed") - 1]
    current = (
        stored[:, FIELDS.index("stim_current_mA1") - 1]
        + stored[:, FIELDS.index("stim_current_mA2") - 1]
    )
    pause_ticks = slice(2 + 30 + 2, 2 + 30 + 2 + 10)  # after the pause and the disarm
    assert not armed[pause_ticks].any()
    assert not current[pause_ticks].any()
    audit = api.audit(session_id)
    states = [e["action"] for e in audit if e["action"].startswith("session.")]
    assert states == [
        f"session.{state}"
        for state in (
            "create", "armed", "running", "paused", "armed", "running", "annotate", "finished"
        )
    ]  # fmt: skip
    [annotated] = [e for e in audit if e["action"] == "session.annotate"]
    assert annotated["actor"] == "res"
    assert annotated["after"] == {"event_id": note["id"], "t_s": note["t_s"], "note": "ok"}


def test_wrong_states_and_a_second_session_are_409_naming_the_state(api: StationApi) -> None:
    code = api.subject()
    session_id = api.session(code)
    response = api.post(f"/sessions/{session_id}/start", Role.RESEARCHER)
    assert response.status_code == 409
    assert "created" in response.json()["detail"]
    response = api.post("/sessions", Role.RESEARCHER, {"subject_code": code, "protocol": PROTOCOL})
    assert response.status_code == 409
    assert f"session {session_id}" in response.json()["detail"]
    assert api.post(f"/sessions/{session_id}/arm", Role.RESEARCHER).status_code == 403
    # The set-up changed after the session was created: arming refuses the stale limits.
    api.ok(api.post(f"/subjects/{code}/setups", Role.CLINICIAN, SETUP), 201)
    response = api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN)
    assert response.status_code == 409
    assert "v1 -> v2" in response.json()["detail"]
    stopped = api.ok(api.post(f"/sessions/{session_id}/stop", Role.CLINICIAN))
    assert stopped["state"] == "aborted"
    assert "before it was armed" in stopped["end_reason"]
    response = api.post(f"/sessions/{session_id}/pause", Role.RESEARCHER)
    assert response.status_code == 409
    assert "aborted" in response.json()["detail"]
    bad = {"subject_code": code, "protocol": {"phases": [{"kind": "rest", "duration_s": -1}]}}
    response = api.post("/sessions", Role.RESEARCHER, bad)
    assert response.status_code == 422
    # pydantic's location names the phase's kind too
    assert response.json()["detail"][0]["loc"] == [
        "body",
        "protocol",
        "phases",
        0,
        "rest",
        "duration_s",
    ]
    outside = {"phases": [{**CONTROL_ONLY["phases"][0], "reference": 2.0}]}
    response = api.post("/sessions", Role.RESEARCHER, {"subject_code": code, "protocol": outside})
    assert response.json()["detail"][0]["loc"] == ["body", "protocol", "phases", 0, "reference"]


def test_exports_download_every_format(api: StationApi) -> None:
    session_id = api.armed_and_started(api.subject(), CONTROL_ONLY)
    api.station.run_virtual(max_ticks=20)
    api.ok(api.post(f"/sessions/{session_id}/stop", Role.RESEARCHER))
    formats = [("csv", b"PK"), ("h5", b"\x89HDF"), ("edf", b"0 "), ("bdf", b"\xffBIOSEMI")]
    formats += [("emg.edf", b"0 "), ("emg.bdf", b"\xffBIOSEMI")]  # the raw eEMG at 4 kHz
    with api.app.state.session_factory() as db:
        emg = read_emg(db, session_id)  # the session wiring recorded every tick's raw frames
    assert (emg.first_tick, emg.ticks) == (0, len(api.recording(session_id)))
    assert np.isfinite(emg.frames).all()
    for fmt, magic in formats:
        response = api.get(f"/sessions/{session_id}/export", params={"format": fmt})
        assert response.status_code == 200, response.text
        assert response.content.startswith(magic), fmt
    assert api.get(f"/sessions/{session_id}/export", params={"format": "xls"}).status_code == 422


def test_the_live_socket_refuses_a_bad_token(api: StationApi) -> None:
    for path, first in (("/api/v1/live?token=nope", None), ("/api/v1/live", {"tok": 1})):
        with api.client.websocket_connect(path) as socket:
            if first is not None:
                socket.send_json(first)
            with pytest.raises(WebSocketDisconnect) as closed:
                socket.receive_json()
        assert closed.value.code == 1008


VALID_PROTOCOL_PHASE = CONTROL_ONLY["phases"][0]


@pytest.fixture(scope="module")
def fuzz_subject(api: StationApi) -> Iterator[str]:
    code = api.subject()
    yield code
    for session in api.ok(api.get("/sessions", params={"subject_code": code})):
        api.end(session["id"])


@hypothesis_settings(max_examples=40)
@given(data=st.data())
def test_random_protocols_never_give_a_5xx(
    api: StationApi, fuzz_subject: str, data: st.DataObject
) -> None:
    phase = data.draw(
        st.tuples(st.sampled_from([*VALID_PROTOCOL_PHASE, "extra"]), JSON_VALUES).map(
            lambda change: {**VALID_PROTOCOL_PHASE, change[0]: change[1]}
        )
        | JSON_VALUES
    )
    body = {"subject_code": fuzz_subject, "protocol": {"phases": [phase]}}
    response = api.client.post(
        "/api/v1/sessions",
        content=json.dumps(body),
        headers={**api.auth(Role.RESEARCHER), "Content-Type": "application/json"},
    )
    assert response.status_code < 500, (body, response.text)


@pytest.mark.postgres
def test_two_stations_on_one_postgresql_run_sessions_at_once(
    postgres_server: TemporaryPostgres, tmp_path_factory: pytest.TempPathFactory
) -> None:
    url = postgres_server.create_database(f"fes_two_{uuid.uuid4().hex[:12]}")
    first = station_api(url, tmp_path_factory.mktemp("a"), "station-a")
    second = station_api(url, tmp_path_factory.mktemp("b"), "station-b")
    apis = [next(first), next(second)]
    try:
        sessions = [api.armed_and_started(api.subject(), CONTROL_ONLY) for api in apis]
        ticks: dict[int, int] = {}

        def run(api: StationApi, session_id: int) -> None:
            ticks[session_id] = api.station.run_virtual()

        threads = [
            threading.Thread(target=run, args=pair) for pair in zip(apis, sessions, strict=True)
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(DEADLINE_S)
        for api, session_id in zip(apis, sessions, strict=True):
            session = api.wait_for_end(session_id)
            assert session["state"] == "finished"
            assert session["station_id"] == api.station.station_id
            assert len(api.recording(session_id)) == ticks[session_id] + 2
        # Each sees both sessions in the shared database, each ran on its own station.
        listed = {s["id"]: s["station_id"] for s in apis[0].ok(apis[0].get("/sessions"))}
        assert listed == {sessions[0]: "station-a", sessions[1]: "station-b"}
    finally:
        for generator in (first, second):
            generator.close()


def test_a_set_up_that_could_never_stimulate_on_this_station_is_refused(api: StationApi) -> None:
    code = api.subject()
    crawling = {
        "channel_limits": [
            {**limit, "max_pulse_width_slew_us_per_pulse": 12.5}
            for limit in SETUP["channel_limits"]
        ]
    }
    api.ok(api.post(f"/subjects/{code}/setups", Role.CLINICIAN, crawling), 201)
    response = api.post("/sessions", Role.RESEARCHER, {"subject_code": code, "protocol": PROTOCOL})
    assert response.status_code == 409
    detail = response.json()["detail"]
    assert "channel 1" in detail
    assert "pulse-width slew 12.5 us per period" in detail
    assert "could never start" in detail
    # The same limits sent to a running session's supervisor are refused too, with an event.
    session_id = api.armed_and_started(api.subject(), CONTROL_ONLY)
    runtime = api.station.view.runtime
    limits = dict(runtime.supervisor.guard.channels)
    slow = {
        channel: replace(value, max_current_slew_mA_per_pulse=0.5)
        for channel, value in limits.items()
    }
    refused = runtime.set_limits(slow, "clin")
    api.station.run_virtual(max_ticks=1)
    with pytest.raises(LimitsRefused, match=r"current slew 0\.5 mA per period"):
        refused.result(timeout=0)
    assert runtime.supervisor.guard.channels == limits
    api.ok(api.post(f"/sessions/{session_id}/stop", Role.CLINICIAN))
