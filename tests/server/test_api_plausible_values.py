"""Plausible physical values through the API: an implausible identification or calibration is a
422 naming the field and its range and is not stored; one saved before the bounds existed
cannot be activated or run (409); the set-up's range of motion narrows the session's safe range."""

from __future__ import annotations

import math
import uuid
from typing import Any

import pytest

from control_core.plausible_ranges import PLANT_RANGES, calcium_pole_range, lambda_pole_range
from server.db import repository
from server.security import Role
from tests.server.station_api import NOMINAL, PROTOCOL, SETUP, StationApi

IDENTIFICATION = {"parameters": NOMINAL, "provenance": {"method": "simulation"}}
CALIBRATION = {"muscle": "anterior_deltoid", "values": {"lambda_base": 0.02, "lambda_max": 0.9}}


def _subject(api: StationApi, setup: dict[str, Any] | None = SETUP) -> str:
    code = f"S-{uuid.uuid4().hex[:8]}"
    api.ok(api.post("/subjects", Role.CLINICIAN, {"code": code}), 201)
    if setup is not None:
        api.ok(api.post(f"/subjects/{code}/setups", Role.CLINICIAN, setup), 201)
    return code


def _snapshot(api: StationApi, code: str) -> Any:
    """The parameter snapshot of a new session of ``code``, stopped again (one per station)."""
    body = {"subject_code": code, "protocol": PROTOCOL}
    session = api.ok(api.post("/sessions", Role.RESEARCHER, body), 201)
    api.ok(api.post(f"/sessions/{session['id']}/stop", Role.RESEARCHER))
    return session["parameter_snapshot"]


def _refusal(api: StationApi, path: str, body: dict[str, Any], status: int = 422) -> Any:
    response = api.post(path, Role.CLINICIAN, body)
    assert response.status_code == status, response.text
    return response.json()["detail"]


IMPLAUSIBLE = [
    ({"Km_J": 1e308}, "Km_J", "0.4015 … 44.2 1/s²"),
    ({"Km_J": 44.3}, "Km_J", "0.4015 … 44.2 1/s²"),
    ({"theta_max1": 1e308}, "theta_max1", "0.1 … 3.142 rad"),
    ({"theta_max1": 60.0}, "theta_max1", "0.1 … 3.142 rad"),  # degrees, not radians
    ({"Ta": 1e308}, "Ta", "station's control period 0.036 s"),
    ({"Ta": 1e-9}, "Ta", "station's control period 0.036 s"),
    ({"b1": 0.99}, "b1", "0 … 0.9646"),
    ({"theta_max1": 3.0, "theta_max2": -0.2}, "theta_max2", "must contain the rest angle 0 rad"),
]


@pytest.mark.parametrize(("change", "field", "allowed"), IMPLAUSIBLE, ids=str)
def test_an_implausible_identification_is_refused_naming_the_field_and_range(
    api: StationApi, change: dict[str, float], field: str, allowed: str
) -> None:
    code = _subject(api)
    path = f"/subjects/{code}/identifications"
    body = {**IDENTIFICATION, "parameters": {**NOMINAL, **change}}
    [error] = _refusal(api, path, body)
    assert error["loc"] == ["body", "parameters", field]
    assert allowed in error["msg"]
    assert api.ok(api.get(path))["versions"] == []


# Each bound's edge with the rest of the model adjusted so that no other rule decides: a small
# Km_J for the smallest Rm_J (Rm_J > Ta·Km_J), a θmax on the other side that keeps rest inside
# the safe range.
EDGE_CONTEXT = {
    "Rm_J": {"Km_J": 0.5},
    "theta_max1": {"theta_max2": -0.5},
    "theta_max2": {"theta_max1": 0.5},
}


def _edges() -> list[tuple[str, float, float]]:
    bounds = {
        **PLANT_RANGES,
        "a": calcium_pole_range(),
        "b1": lambda_pole_range(),
        "b2": lambda_pole_range(),
    }
    return [
        (name, edge, beyond)
        for name, bound in bounds.items()
        for edge, beyond in (
            (bound.low, math.nextafter(bound.low, -math.inf)),
            (bound.high, math.nextafter(bound.high, math.inf)),
        )
        if beyond >= 0.0 or name not in ("a", "b1", "b2")  # a negative pole: a 422 anyway
    ]


@pytest.mark.parametrize(("name", "edge", "beyond"), _edges(), ids=str)
def test_each_identification_bound_is_inclusive_and_the_next_value_refused(
    api: StationApi, name: str, edge: float, beyond: float
) -> None:
    code = _subject(api)
    path = f"/subjects/{code}/identifications"
    parameters = {**NOMINAL, **EDGE_CONTEXT.get(name, {})}
    [error] = _refusal(api, path, {**IDENTIFICATION, "parameters": {**parameters, name: beyond}})
    assert error["loc"] == ["body", "parameters", name]
    body = {**IDENTIFICATION, "parameters": {**parameters, name: edge}}
    assert api.ok(api.post(path, Role.RESEARCHER, body), 201)["parameters"][name] == edge


def test_an_identification_saved_before_the_bounds_cannot_be_activated_or_run(
    api: StationApi,
) -> None:
    code = _subject(api)
    path = f"/subjects/{code}/identifications"
    api.ok(api.post(path, Role.CLINICIAN, IDENTIFICATION), 201)
    with api.app.state.session_factory.begin() as db:  # as an older station stored it
        subject = repository.get_subject(db, code)
        user = repository.get_user(db, "res")
        repository.create_identification_version(
            db,
            subject=subject,
            parameters={**NOMINAL, "Ta": 1e-9},
            fit_metrics={},
            provenance={"method": "legacy"},
            actor=user,
        )
    body = {"subject_code": code, "protocol": PROTOCOL}
    refused = api.post("/sessions", Role.RESEARCHER, body)
    assert refused.status_code == 409, refused.text
    assert "identification v2" in refused.json()["detail"]
    assert "parameters.Ta" in refused.json()["detail"]
    api.ok(api.post(f"{path}/1/activate", Role.CLINICIAN))
    refused = api.post(f"{path}/2/activate", Role.CLINICIAN)
    assert refused.status_code == 409, refused.text
    assert "parameters.Ta: must equal the station's control period 0.036 s" in refused.text
    assert api.ok(api.get(f"{path}/active"))["version"] == 1


IMPLAUSIBLE_CALIBRATIONS: list[tuple[dict[str, Any], list[str]]] = [
    ({"lambda_base": -0.5, "lambda_max": -0.1}, ["values", "lambda_base"]),
    ({"lambda_base": 0.02, "lambda_max": 1e308}, ["values", "lambda_max"]),
    ({"lambda_base": 0.02, "lambda_max": 0.9, "noise_std": 0.5}, ["values", "noise_std"]),
    (
        {
            "lambda_base": 0.02,
            "lambda_max": 0.9,
            "controller": {"gain": 1e308, "v_min": 0.1, "v_max": 1.0},
        },
        ["values", "controller", "gain"],
    ),
    (
        {
            "lambda_base": 0.02,
            "lambda_max": 0.9,
            "curve": {"shape": "clipped_linear", "threshold": 0.2, "saturation": 0.6},
            "controller": {"gain": 0.8, "v_min": 0.1, "v_max": 1.0},  # 0.8 · 2.5 = 2: marginal
        },
        ["values", "controller", "gain"],
    ),
]


@pytest.mark.parametrize(("values", "loc"), IMPLAUSIBLE_CALIBRATIONS, ids=str)
def test_an_implausible_calibration_is_refused_and_not_stored(
    api: StationApi, values: dict[str, Any], loc: list[str]
) -> None:
    code = _subject(api)
    path = f"/subjects/{code}/calibrations"
    errors = _refusal(api, path, {**CALIBRATION, "values": values})
    assert ["body", *loc] == errors[0]["loc"]
    assert api.ok(api.get(path)) == []


def test_a_calibration_just_inside_the_stability_bound_is_stored(api: StationApi) -> None:
    """0.79 · max rc′ = 0.79 · 2.5 < 2, beside the refused marginal gain 0.8 above."""
    code = _subject(api)
    marginal = IMPLAUSIBLE_CALIBRATIONS[-1][0]
    values = {**marginal, "controller": {**marginal["controller"], "gain": 0.79}}
    saved = api.ok(
        api.post(
            f"/subjects/{code}/calibrations", Role.CLINICIAN, {**CALIBRATION, "values": values}
        ),
        201,
    )
    assert saved["values"]["controller"]["gain"] == 0.79


def test_the_set_up_range_of_motion_narrows_the_sessions_safe_range(api: StationApi) -> None:
    setup = {**SETUP, "angle_min_rad": -0.3, "angle_max_rad": 0.25}
    code = _subject(api, setup)
    saved = api.ok(api.get(f"/subjects/{code}/setups/active"))
    assert (saved["angle_min_rad"], saved["angle_max_rad"]) == (-0.3, 0.25)
    api.ok(api.post(f"/subjects/{code}/identifications", Role.CLINICIAN, IDENTIFICATION), 201)
    snapshot = _snapshot(api, code)
    assert snapshot["range_of_motion_rad"] == [-0.3, 0.25]
    assert snapshot["angle_range_rad"] == [-0.3, 0.25]
    assert snapshot["supervisor"]["angle_range_rad"] == [-0.3, 0.25]


def test_without_a_range_of_motion_the_models_range_applies(api: StationApi) -> None:
    code = _subject(api)
    api.ok(api.post(f"/subjects/{code}/identifications", Role.CLINICIAN, IDENTIFICATION), 201)
    snapshot = _snapshot(api, code)
    low, high = NOMINAL["theta_max2"], NOMINAL["theta_max1"]
    margin = 0.1 * (high - low)
    assert snapshot["range_of_motion_rad"] is None
    assert snapshot["angle_range_rad"] == pytest.approx([low + margin, high - margin])


BAD_RANGES = [
    ({"angle_min_rad": -0.3}, "angle_max_rad"),
    ({"angle_max_rad": 0.3}, "angle_min_rad"),
    ({"angle_min_rad": 0.1, "angle_max_rad": 0.3}, "angle_min_rad"),
    ({"angle_min_rad": -0.3, "angle_max_rad": 0.0}, "angle_max_rad"),
    ({"angle_min_rad": -3.2, "angle_max_rad": 0.3}, "angle_min_rad"),
]


@pytest.mark.parametrize(("change", "field"), BAD_RANGES, ids=str)
def test_a_range_of_motion_must_lie_around_the_rest_angle(
    api: StationApi, change: dict[str, float], field: str
) -> None:
    code = _subject(api, setup=None)
    [error] = _refusal(api, f"/subjects/{code}/setups", {**SETUP, **change})
    assert error["loc"] == ["body", field]
    assert api.ok(api.get(f"/subjects/{code}/setups"))["versions"] == []
