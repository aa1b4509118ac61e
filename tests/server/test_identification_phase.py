"""A protocol's identification phase on the simulated station (virtual clock): its plan is in
the session's snapshot before it starts, and when the session ends the phase's rows are
identified and stored as a new, inactive identification version with its provenance."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from control_core.errors import ParameterError
from control_core.pipeline import PHASE_CODES, PipelinePhase
from control_core.signals import SAMPLE_PERIOD_S
from server.db import repository
from server.identification_output import REQUIRED_COLUMNS, read_recording_csv, select_rows
from server.protocol_schemas import build_protocol
from server.security import Role
from server.services import identification_phase
from server.services.identification_phase import (
    METHOD,
    OUTCOME_EVENT,
    PhaseOutcome,
    phase_outcome,
    store_phase_identification,
)
from tests.server.station_api import PROTOCOL, USERS, StationApi
from tests.waiting import wait_until

SEGMENT_S = 6.0
PHASE = {"kind": "identification", "segment_s": SEGMENT_S, "seed": 4}
IDENTIFYING = {"phases": [*PROTOCOL["phases"][:2], PHASE]}
RANGE = (-0.5, 0.4)
FIT_WAIT_S = 120.0
"""The fit takes seconds; on a loaded 2-core machine, tens of them."""


def _versions(api: StationApi, code: str) -> list[dict[str, Any]]:
    return api.ok(api.get(f"/subjects/{code}/identifications"))["versions"]


@pytest.fixture(scope="module")
def identified(api: StationApi) -> tuple[str, int, dict[str, Any]]:
    """A subject, its identifying session (ended) and the version it stored."""
    code = api.subject()
    session_id = api.armed_and_started(code, IDENTIFYING)
    api.station.run_virtual()
    assert api.wait_for_end(session_id)["state"] == "finished"
    wait_until(lambda: len(_versions(api, code)) == 2, FIT_WAIT_S, what="the stored version")
    return code, session_id, _versions(api, code)[-1]


def test_the_plan_is_in_the_snapshot_before_the_session_starts(api: StationApi) -> None:
    code = api.subject()
    session_id = api.session(code, IDENTIFYING)
    session = api.ok(api.get(f"/sessions/{session_id}"))
    assert session["state"] == "created"
    (plan,) = session["parameter_snapshot"]["identification_plan"]
    assert plan["phase"] == 2
    assert plan["duration_s"] == 6 * SEGMENT_S
    assert plan["fit_s"] == pytest.approx(0.7 * 6 * SEGMENT_S)
    assert [s["muscles"] for s in plan["segments"]] == ["1", "2", "both", "1", "2", "both"]
    assert [s["floor"] for s in plan["segments"]] == [0.0, 0.0, 0.1, 0.1, 0.1, 0.0]
    # 25.2 s of fit part: below the 40 s of a good one, above the 30 s a usable one needs.
    assert plan["expected_verdict"] == "usable"
    assert "25.2 s < 40 s" in plan["expected_reason"]
    api.end(session_id)


def test_the_ended_phase_is_stored_as_an_inactive_version(
    api: StationApi, identified: tuple[str, int, dict[str, Any]]
) -> None:
    code, session_id, stored = identified
    listed = api.ok(api.get(f"/subjects/{code}/identifications"))
    assert listed["active_version"] == 1
    assert [v["version"] for v in listed["versions"]] == [1, 2] == [1, stored["version"]]
    provenance = stored["provenance"]
    assert provenance["method"] == METHOD
    assert provenance["source_session_ids"] == [session_id]
    ticks = provenance["ticks"]
    # The phase's ticks but the few of the ramp to v_min before the λ-loops close.
    planned = round(6 * SEGMENT_S / SAMPLE_PERIOD_S)
    assert 0.95 * planned <= ticks["count"] <= planned
    assert provenance["excitation"]["phase_ticks"] == {"identification": ticks["count"]}
    assert provenance["excitation"]["protocol_phases"][0]["kind"] == "identification"
    assert provenance["excitation"]["protocol_phases"][0]["seed"] == 4
    quality = provenance["quality"]
    assert quality["verdict"] in ("good", "usable", "redo")
    assert quality["n_fit"] + quality["n_validation"] == ticks["count"]
    assert stored["fit_metrics"]["nrmse"] == quality["nrmse"]


def _outcomes(api: StationApi, session_id: int) -> list[dict[str, Any]]:
    events = api.ok(api.get(f"/sessions/{session_id}/events"))
    return [event for event in events if event["kind"] == OUTCOME_EVENT]


def test_the_outcome_is_one_event_of_the_session(
    api: StationApi, identified: tuple[str, int, dict[str, Any]]
) -> None:
    code, session_id, stored = identified
    (event,) = _outcomes(api, session_id)
    verdict = stored["provenance"]["quality"]["verdict"]
    assert event["data"] == {"version": stored["version"], "verdict": verdict}
    assert event["message"] == (
        f"identification v{stored['version']} stored, inactive until a clinician activates it; "
        f"verdict {verdict}: {stored['provenance']['quality']['reason']}"
    )
    assert event["t_s"] == pytest.approx(api.recording(session_id)[-1, 0])  # the last tick
    with api.app.state.session_factory() as db:
        assert phase_outcome(db, session_id) == PhaseOutcome(stored["version"], event["message"])
        other = api.session(code)  # no identification phase: no outcome, ever
        assert phase_outcome(db, other) is None
    api.end(other)


def test_a_failing_fit_is_an_outcome_too(
    api: StationApi,
    identified: tuple[str, int, dict[str, Any]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    code, session_id, _ = identified

    def failing(*_args: object, **_kwargs: object) -> None:
        raise RuntimeError("the disk is full")

    monkeypatch.setattr(identification_phase, "identify_session", failing)
    factory = api.app.state.session_factory
    with factory() as db:
        clinician_id = repository.get_user(db, USERS[Role.CLINICIAN]).id
    assert store_phase_identification(factory, session_id, clinician_id) is None
    latest = _outcomes(api, session_id)[-1]
    assert latest["message"] == "no identification stored: it failed: the disk is full"
    assert latest["data"] == {"version": None, "verdict": None}
    with factory() as db:
        assert phase_outcome(db, session_id) == PhaseOutcome(None, latest["message"])
    assert len(_versions(api, code)) == 2  # nothing stored by the failed run


def test_the_phase_is_built_with_its_stop_at_the_safe_range() -> None:
    protocol = build_protocol(
        {"phases": [{"kind": "identification"}]}, 0.036, angle_range_rad=RANGE
    )
    (phase,) = protocol.phases
    assert phase.kind is PipelinePhase.IDENTIFICATION
    assert phase.ticks == round(60.0 / 0.036)
    assert phase.excitation is not None
    assert phase.excitation.stop_range_rad == RANGE
    assert (phase.excitation.hold_s, phase.excitation.co_contraction) == (0.4, (0.0, 0.1))


@pytest.mark.parametrize(
    ("fields", "field"),
    [
        ({"low": 0.9, "high": 0.5}, "phases[0].high"),
        ({"co_contraction": [0.0, 0.95]}, "phases[0].co_contraction"),
        ({"co_contraction": [0.0]}, "phases[0].co_contraction"),
        ({"segment_s": 0.5}, "phases[0].segment_s"),
        ({"amplitude_rad": 0.1}, "phases[0].amplitude_rad"),
    ],
)
def test_a_bad_phase_names_its_field(fields: dict[str, Any], field: str) -> None:
    with pytest.raises(ParameterError) as raised:
        build_protocol({"phases": [{"kind": "identification", **fields}]}, 0.036)
    assert raised.value.field == field


def test_a_bad_phase_is_a_422_and_creates_no_session(api: StationApi) -> None:
    code = api.subject()
    phase = {"kind": "identification", "low": 0.9, "high": 0.5}
    body = {"subject_code": code, "protocol": {"phases": [phase]}}
    response = api.post("/sessions", Role.RESEARCHER, body)
    assert response.status_code == 422, response.text
    [error] = response.json()["detail"]
    assert error["loc"] == ["body", "protocol", "phases", 0, "high"]
    assert "low < high" in error["msg"]
    assert api.ok(api.get("/sessions", params={"subject_code": code})) == []


def test_the_rows_of_the_phase_are_taken_before_a_longer_closed_loop_run(tmp_path: Path) -> None:
    n, identifying = 200, 60
    phase = np.where(np.arange(n) < identifying, "identification", "angle_control")
    rng = np.random.default_rng(2)
    signals = {name: rng.uniform(0.0, 0.5, n) for name in REQUIRED_COLUMNS}
    path = tmp_path / "result.csv"
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow([*REQUIRED_COLUMNS, "closed_loop", "phase"])
        for k in range(n):
            writer.writerow([*(signals[name][k] for name in REQUIRED_COLUMNS), 1.0, phase[k]])
    columns = read_recording_csv(path)
    assert columns["phase"][0] == PHASE_CODES[PipelinePhase.IDENTIFICATION]
    selected = select_rows(path, columns, phases=columns["phase"])
    assert (selected.first_row, selected.record.n_samples) == (0, identifying)
    # Without the phases: the longest run of closed-loop rows, all of them.
    assert select_rows(path, columns).record.n_samples == n
