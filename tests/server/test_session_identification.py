"""``POST /sessions/{id}/identification`` and ``fes-station identify --session``: the model of
a session recorded through the real app on the simulated station (virtual clock), saved as an
inactive identification version; activating it changes the next session, not the running one.

The excitation is a calibration, a gain tuning and 40 s of angle control: steps of the angle
reference every 2 s with steps of the co-contraction Tcc_d (which drive both muscles at the
same angle). On the simulated subject the fit is ``usable`` and, against its true model, gives
Km/J −4 %, Rm/J +10 %, the torque factors ks_i·θmax_i within 2 %, a +0.017 and b_i about
+0.07 (the tuned λ-loops are slower than Table I's b_i); ks_i and θmax_i one by one are far off
(the record's ±0.25 rad barely changes the muscles' torque-angle lines). Steps to angles ≥ 0
alone give a ``redo`` (ks2_J's standard error about 100 %).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import pytest

from control_core.parameters import parameter_set_from_mapping
from fes_station.cli import main
from server.api.identification_schemas import STORED_EXAMPLE
from server.security import Role
from server.services import session_identification
from server.services.health import package_version
from tests.server.station_api import DEADLINE_S, NOMINAL, PROTOCOL, StationApi

LEVELS_RAD = [0.0, 0.2, -0.2, 0.15, -0.25, 0.25, 0.0, -0.2, 0.1, 0.2]
LEVELS_RAD += [-0.1, 0.05, -0.25, 0.2, 0.0, 0.1, -0.2, 0.25, -0.15, 0.0]
STEP_S = 2.0
CONTROL_S = len(LEVELS_RAD) * STEP_S
CALIBRATION = PROTOCOL["phases"][:2]
ANGLE_STEPS = {"shape": "steps", "levels_rad": LEVELS_RAD, "step_duration_s": STEP_S}
CO_CONTRACTION = {"shape": "steps", "levels": [0.0, 0.3, 0.1, 0.5], "step_duration_s": 7.1}
EXCITATION = {
    "phases": [
        *CALIBRATION,
        {
            "kind": "angle_control",
            "duration_s": CONTROL_S,
            "reference": ANGLE_STEPS,
            "Tcc_d": CO_CONTRACTION,
        },
    ]
}
SHORT_CONTROL = {"phases": [PROTOCOL["phases"][3]]}
OPEN_LOOP_ONLY = {"phases": [{"kind": "rest", "duration_s": 1.0}]}


def _recorded(api: StationApi, code: str, protocol: dict[str, Any]) -> int:
    session_id = api.armed_and_started(code, protocol)
    api.station.run_virtual()
    assert api.wait_for_end(session_id)["state"] == "finished"
    return session_id


def _versions(api: StationApi, code: str) -> dict[str, Any]:
    return api.ok(api.get(f"/subjects/{code}/identifications"))


def _identify(api: StationApi, session_id: int, body: Any = None, role: Role = Role.CLINICIAN):
    return api.post(f"/sessions/{session_id}/identification", role, body)


@pytest.fixture(scope="module")
def excited(api: StationApi) -> tuple[str, int]:
    """A subject and its session recorded with :data:`EXCITATION`."""
    code = api.subject()
    return code, _recorded(api, code, EXCITATION)


def _torque(parameters: dict[str, float], i: int) -> float:
    return parameters[f"ks{i}_J"] * parameters[f"theta_max{i}"]


def test_a_recorded_session_gives_an_inactive_version_close_to_the_subject(
    api: StationApi, excited: tuple[str, int]
) -> None:
    code, session_id = excited
    before = _versions(api, code)
    stored = api.ok(_identify(api, session_id), 201)

    assert stored["version"] == before["versions"][-1]["version"] + 1
    after = _versions(api, code)
    assert after["active_version"] == before["active_version"] == 1
    assert [v["version"] for v in after["versions"]] == [1, stored["version"]]

    parameters = stored["parameters"]
    assert parameters["Km_J"] == pytest.approx(NOMINAL["Km_J"], rel=0.1)
    assert parameters["Rm_J"] == pytest.approx(NOMINAL["Rm_J"], rel=0.15)
    for i in (1, 2):
        assert _torque(parameters, i) == pytest.approx(_torque(NOMINAL, i), rel=0.05)
        assert parameters[f"b{i}"] == pytest.approx(NOMINAL[f"b{i}"], abs=0.1)
    assert parameters["a"] == pytest.approx(NOMINAL["a"], abs=0.05)
    # The angle controller's design is carried over from the active version, not identified.
    for name in ("d", "Tr", "s1", "s2"):
        assert parameters[name] == before["versions"][0]["parameters"][name]

    # The OpenAPI example shows what is stored.
    assert set(stored["parameters"]) == set(STORED_EXAMPLE["parameters"])
    assert set(stored["provenance"]) == set(STORED_EXAMPLE["provenance"])
    assert set(stored["provenance"]["quality"]) == set(STORED_EXAMPLE["provenance"]["quality"])
    provenance = stored["provenance"]
    assert provenance["source_session_ids"] == [session_id]
    assert provenance["software_version"] == package_version()
    ticks = provenance["ticks"]
    # Nearly all of the 40 s of angle control: the λ-loops close a few ticks into it.
    assert 0.98 * CONTROL_S / 0.036 < ticks["count"] <= CONTROL_S / 0.036
    assert provenance["excitation"]["phase_ticks"] == {"angle_control": ticks["count"]}
    assert provenance["excitation"]["protocol_phases"] == [EXCITATION["phases"][2]]
    quality = provenance["quality"]
    assert quality["verdict"] in ("good", "usable")
    assert quality["n_fit"] + quality["n_validation"] == ticks["count"]
    assert quality["nrmse"] < 0.15
    assert set(quality["standard_errors"]) >= {"Km_J", "Rm_J", "a"}
    assert stored["fit_metrics"]["nrmse"] == quality["nrmse"]
    assert stored["fit_metrics"]["standard_error.Km_J"] == quality["standard_errors"]["Km_J"]
    assert stored["fit_metrics"]["loop_r_squared.b1"] == quality["loop_r_squared"]["b1"]

    audit = api.ok(
        api.get("/audit", Role.RESEARCHER, params={"target": f"subject:{code}/identification"})
    )
    created = [e for e in audit if e["after"] and e["after"].get("version") == stored["version"]]
    assert [(e["action"], e["actor"], e["after"]["active"]) for e in created] == [
        ("identification.create", "clin", False)
    ]


def test_activation_changes_the_next_session_and_not_the_running_one(
    api: StationApi, excited: tuple[str, int]
) -> None:
    code, session_id = excited
    identified = api.ok(_identify(api, session_id), 201)
    active = api.ok(api.get(f"/subjects/{code}/identifications/active"))
    running = api.armed_and_started(code, SHORT_CONTROL)
    view = api.station.view
    assert view is not None
    assert view.session_id == running

    activated = api.post(
        f"/subjects/{code}/identifications/{identified['version']}/activate", Role.CLINICIAN
    )
    assert api.ok(activated)["version"] == identified["version"]

    old_model = parameter_set_from_mapping(active["parameters"])
    new_model = parameter_set_from_mapping(identified["parameters"])
    assert new_model.plant != old_model.plant
    assert view.runtime.tick.pipeline.config.parameters == old_model
    snapshot = api.ok(api.get(f"/sessions/{running}"))["parameter_snapshot"]
    assert snapshot["identification"]["version"] == active["version"]
    api.station.run_virtual()
    assert api.wait_for_end(running)["state"] == "finished"
    assert view.runtime.tick.pipeline.config.parameters == old_model

    following = api.armed_and_started(code, SHORT_CONTROL)
    snapshot = api.ok(api.get(f"/sessions/{following}"))["parameter_snapshot"]
    assert snapshot["identification"] == {
        "version": identified["version"],
        "parameters": identified["parameters"],
    }
    assert snapshot["pipeline"]["parameters"]["plant"]["Km_J"] == new_model.plant.Km_J
    next_view = api.station.view
    assert next_view is not None
    assert next_view.session_id == following
    assert next_view.runtime.tick.pipeline.config.parameters == new_model
    api.station.run_virtual()
    assert api.wait_for_end(following)["state"] == "finished"


def test_a_redo_is_refused_unless_asked_for_and_then_kept_inactive(api: StationApi) -> None:
    code = api.subject()
    session_id = _recorded(api, code, EXCITATION)
    before = _versions(api, code)

    # Fitted on the first 10 % of the rows, the model misses the held-out angle.
    short_fit = {"fit_fraction": 0.1}
    refused = _identify(api, session_id, short_fit)
    assert refused.status_code == 422
    (issue,) = refused.json()["detail"]
    assert issue["loc"] == ["body", "store_redo"]
    assert "verdict is 'redo' (the model misses the held-out angle" in issue["msg"]
    # 20 s of rows are too few for any model: nothing to keep.
    window = {"start_s": 20.0, "end_s": 40.0, "store_redo": True}
    too_short = _identify(api, session_id, window)
    assert too_short.status_code == 409
    assert "gives no usable model: the record is too short" in too_short.json()["detail"]
    assert _versions(api, code) == before

    kept = api.ok(_identify(api, session_id, {**short_fit, "store_redo": True}), 201)
    assert kept["provenance"]["quality"]["verdict"] == "redo"
    assert kept["provenance"]["options"]["fit_fraction"] == 0.1
    assert _versions(api, code)["active_version"] == before["active_version"]


def test_refusals_change_nothing(api: StationApi, excited: tuple[str, int]) -> None:
    code, session_id = excited
    before = _versions(api, code)

    assert _identify(api, 999_999).status_code == 404
    viewer = _identify(api, session_id, role=Role.VIEWER)
    assert viewer.status_code == 403
    for body, field in (
        ({"fit_fraction": 1.0}, "fit_fraction"),
        ({"start_s": 30.0, "end_s": 10.0}, None),
        ({"arm_model": "rigid"}, "arm_model"),
        ({"store_redo": 1}, "store_redo"),
    ):
        response = _identify(api, session_id, body)
        assert response.status_code == 422, body
        if field is not None:
            assert response.json()["detail"][0]["loc"] == ["body", field]

    open_loop = _recorded(api, code, OPEN_LOOP_ONLY)
    response = _identify(api, open_loop)
    assert response.status_code == 409
    assert "no closed-loop rows" in response.json()["detail"]

    window = _identify(api, session_id, {"start_s": 0.0, "end_s": 0.5})  # calibration only
    assert window.status_code == 409

    running = api.armed_and_started(code, SHORT_CONTROL)
    response = _identify(api, running)
    assert response.status_code == 409
    assert response.json()["detail"].startswith(f"session {running} is running")
    api.ok(api.post(f"/sessions/{running}/stop", Role.RESEARCHER))

    never_run = api.session(code, SHORT_CONTROL)
    api.ok(api.post(f"/sessions/{never_run}/stop", Role.RESEARCHER))
    response = _identify(api, never_run)
    assert response.status_code == 409
    assert response.json()["detail"] == f"session {never_run} has no recorded ticks"

    assert _versions(api, code) == before


def test_the_emergency_stop_answers_while_an_identification_runs(
    api: StationApi, excited: tuple[str, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    _, session_id = excited
    fitting, release = threading.Event(), threading.Event()
    identify = session_identification.identify_model

    def held_identify(*args: Any, **kwargs: Any) -> Any:
        fitting.set()
        assert release.wait(DEADLINE_S)
        return identify(*args, **kwargs)

    monkeypatch.setattr(session_identification, "identify_model", held_identify)
    answers: list[int] = []
    worker = threading.Thread(target=lambda: answers.append(_identify(api, session_id).status_code))
    worker.start()
    try:
        assert fitting.wait(DEADLINE_S)
        stop = api.post(f"/sessions/{session_id}/emergency-stop", Role.VIEWER)
        assert stop.status_code == 200
        assert api.get(f"/sessions/{session_id}").status_code == 200
        assert answers == []  # the identification is still being fitted
    finally:
        release.set()
        worker.join(DEADLINE_S)
    assert answers == [201]


def test_the_command_identifies_a_stored_session_as_the_api_does(
    api: StationApi, excited: tuple[str, int], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _code, session_id = excited
    stored = api.ok(_identify(api, session_id), 201)
    url = api.app.state.settings.database_url
    out = tmp_path / "out"
    args = ["identify", "--session", str(session_id), "--out", str(out), "--database-url", url]
    assert main(args) == 0
    document = json.loads((out / "identification.json").read_text())
    for name in ("Km_J", "Rm_J", "theta_max1", "theta_max2", "ks1_J", "ks2_J", "a", "b1", "b2"):
        assert document[name] == stored["parameters"][name]
    assert document["quality"] == stored["provenance"]["quality"]
    assert document["source"]["recording"] == f"session {session_id}"
    assert (out / "identification.png").is_file()
    assert f"verdict: {document['quality']['verdict']}" in capsys.readouterr().out

    assert main(["identify", "--session", "999999", "--out", str(out), "--database-url", url]) == 2
    assert "error: --session: no session 999999" in capsys.readouterr().err
