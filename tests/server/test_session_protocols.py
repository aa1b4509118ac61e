"""A session's typed protocol through the real app: stored profiles frozen into the session,
one safe range for phases and profiles, and a bounded cost for the largest protocol."""

from __future__ import annotations

import os
import tracemalloc
import uuid
from typing import Any

import numpy as np
import pytest

from control_core.parameters import parameter_set_from_mapping
from server.protocol_schemas import MAX_PHASE_DURATION_S, MAX_PHASES, build_protocol
from server.safety.supervisor import SupervisorConfig
from server.security import Role
from server.services.live import FIELDS
from tests.server.station_api import NOMINAL, StationApi

MIB = 2**20
LARGEST_PROTOCOL_PEAK_MIB = 8
"""The most memory creating a session with the largest accepted protocol may allocate at once
(tracemalloc's peak over the whole request; measured: 1.5 MiB). The phases' references are
shapes evaluated per tick, never arrays of their duration: sampling them as before (two float64
arrays per phase) would take 100 x 400 000 x 16 B = 610 MiB."""
LARGEST_PROTOCOL_RSS_MIB = 32
"""The most the process's resident set may grow over a second such request (/proc/self/statm):
looser than the peak, as the allocator keeps some freed memory."""
PLANT = parameter_set_from_mapping(NOMINAL).plant
SAFE_RANGE = SupervisorConfig.for_plant(PLANT).angle_range_rad


def _profile(api: StationApi, name: str, levels: list[float], **extra: Any) -> dict[str, Any]:
    definition = {"shape": "steps", "levels_rad": levels, "step_duration_s": 0.36}
    body = {"name": name, "definition": definition, **extra}
    return api.ok(api.post("/reference-profiles", Role.RESEARCHER, body), 201)


def _control(reference: object, duration_s: float = 1.44) -> dict[str, Any]:
    return {"phases": [{"kind": "angle_control", "duration_s": duration_s, "reference": reference}]}


def test_a_named_profile_is_frozen_into_the_session_and_played(api: StationApi) -> None:
    code = api.subject()
    name = f"fig7-{uuid.uuid4().hex[:6]}"
    _profile(api, name, [0.0, 0.03, 0.06, 0.03])
    session_id = api.session(code, _control({"profile": name}))
    _profile(api, name, [0.0, -0.05])  # v2, after the session was created
    snapshot = api.ok(api.get(f"/sessions/{session_id}"))["parameter_snapshot"]
    reference = snapshot["protocol"]["phases"][0]["reference"]
    assert reference["levels_rad"] == [0.0, 0.03, 0.06, 0.03]
    assert snapshot["protocol_profiles"] == {"phases[0].reference": {"name": name, "version": 1}}

    assert api.ok(api.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))["state"] == "armed"
    api.ok(api.post(f"/sessions/{session_id}/start", Role.RESEARCHER))
    api.station.run_virtual()
    assert api.wait_for_end(session_id)["state"] == "finished"
    stored = api.recording(session_id)
    theta_ref = stored[:, FIELDS.index("theta_ref") - 1]
    # Uncalibrated, the pipeline holds angle control off, but plays the requested reference.
    played = theta_ref[stored[:, FIELDS.index("phase_requested") - 1] == 3.0]  # angle control
    np.testing.assert_array_equal(played, np.repeat([0.0, 0.03, 0.06, 0.03], 10))

    # An explicit version, the newest one otherwise.
    second = api.session(code, _control({"profile": name, "version": 2}))
    protocol = api.ok(api.get(f"/sessions/{second}"))["parameter_snapshot"]["protocol"]
    assert protocol["phases"][0]["reference"]["levels_rad"] == [0.0, -0.05]
    api.ok(api.post(f"/sessions/{second}/stop", Role.CLINICIAN))


@pytest.mark.parametrize(
    ("reference", "why"),
    [
        ({"profile": "never-saved"}, "no reference profile"),
        ({"profile": "{name}", "version": 9}, "v9"),
        ({"profile": "{torque}"}, "has no theta_ref"),
        ({"profile": "{unchecked}"}, "safe range"),
    ],
)
def test_a_bad_named_profile_is_a_422_naming_the_reference(
    api: StationApi, reference: dict[str, Any], why: str
) -> None:
    code = api.subject()
    names = {key: f"{key}-{uuid.uuid4().hex[:6]}" for key in ("name", "torque", "unchecked")}
    _profile(api, names["name"], [0.0, 0.02])
    torque = {"shape": "csv", "csv": "t,Td,Tcc_d\n0,0.1,0\n1,0.2,0"}
    body = {"name": names["torque"], "definition": torque}
    api.ok(api.post("/reference-profiles", Role.RESEARCHER, body), 201)
    # Saved without a subject: only the schema's bounds applied, the session checks the rest.
    beyond = (SAFE_RANGE[1] + PLANT.theta_max1) / 2.0  # inside the model, outside the safe range
    _profile(api, names["unchecked"], [0.0, beyond])
    reference = {k: v.format(**names) if isinstance(v, str) else v for k, v in reference.items()}
    body = {"subject_code": code, "protocol": _control(reference)}
    response = api.post("/sessions", Role.RESEARCHER, body)
    assert response.status_code == 422, response.text
    [error] = response.json()["detail"]
    assert error["loc"] == ["body", "protocol", "phases", 0, "reference"]
    assert why in error["msg"]
    assert api.ok(api.get("/sessions", params={"subject_code": code})) == []


@pytest.mark.parametrize("duration_s", [1e6, 1e308])
def test_an_overlong_phase_is_a_422_naming_duration_s(api: StationApi, duration_s: float) -> None:
    body = {"subject_code": api.subject(), "protocol": _control(0.0, duration_s)}
    response = api.post("/sessions", Role.RESEARCHER, body)
    assert response.status_code == 422, response.text
    [error] = response.json()["detail"]
    assert error["loc"] == ["body", "protocol", "phases", 0, "angle_control", "duration_s"]
    assert f"{MAX_PHASE_DURATION_S:g}" in error["msg"]


def _largest_protocol() -> dict[str, Any]:
    """MAX_PHASES phases of MAX_PHASE_DURATION_S, each angle control of a sine and a ramp."""
    low, high = SAFE_RANGE
    middle, swing = (low + high) / 2, (high - low) / 4
    phase = {
        "kind": "angle_control",
        "duration_s": MAX_PHASE_DURATION_S,
        "reference": {"shape": "sine", "offset_rad": middle, "amplitude_rad": swing,
                      "frequency_hz": 0.1},
        "Tcc_d": {"shape": "ramp", "start": 0.0, "end": 0.1, "ramp_duration_s": 60.0},
    }  # fmt: skip
    return {"phases": [phase] * MAX_PHASES}


def _resident_bytes() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_the_largest_protocol_is_created_within_a_stated_memory_bound(api: StationApi) -> None:
    """Over the whole request (parsing, the range checks on every phase, the snapshot, the
    database row): a tracemalloc peak, then the growth of RSS, far below sampling the phases."""
    body = {"subject_code": api.subject(), "protocol": _largest_protocol()}
    tracemalloc.start()
    try:
        response = api.post("/sessions", Role.RESEARCHER, body)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    session = api.ok(response, 201)
    assert peak < LARGEST_PROTOCOL_PEAK_MIB * MIB, f"peak {peak / MIB:.1f} MiB"
    plan = build_protocol(session["parameter_snapshot"]["protocol"], 0.036)
    assert plan.ticks == MAX_PHASES * 400_000  # 400 h of ticks, none of them sampled
    api.ok(api.post(f"/sessions/{session['id']}/stop", Role.CLINICIAN))

    before = _resident_bytes()
    session = api.ok(api.post("/sessions", Role.RESEARCHER, body), 201)
    growth = _resident_bytes() - before
    assert growth < LARGEST_PROTOCOL_RSS_MIB * MIB, f"RSS grew {growth / MIB:.1f} MiB"
    api.ok(api.post(f"/sessions/{session['id']}/stop", Role.CLINICIAN))
