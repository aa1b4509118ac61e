"""Parameter sets: Table I presets, validation, the JSON field names."""

from __future__ import annotations

import math
from dataclasses import FrozenInstanceError

import pytest

from control_core.errors import ParameterError
from control_core.parameters import (
    PRESETS,
    AngleControllerParameters,
    PlantParameters,
    parameter_set_from_mapping,
    parameter_set_to_mapping,
)

TABLE_1A = {
    "Km_J": 4.015,
    "Rm_J": 1.28,
    "theta_max1": 0.52,
    "theta_max2": -1.57,
    "ks1_J": 4.84,
    "ks2_J": 2.357,
    "a": 0.678,
    "b1": 0.811,
    "b2": 0.845,
}


def test_presets_hold_table_1() -> None:
    a = PRESETS["table-1a"].plant
    assert (a.Km_J, a.Rm_J, a.theta_max1, a.theta_max2) == (4.015, 1.28, 0.52, -1.57)
    assert (a.ks1_J, a.ks2_J, a.a, a.b1, a.b2, a.Ta) == (4.84, 2.357, 0.678, 0.811, 0.845, 0.036)
    b = PRESETS["table-1b"]
    assert (b.plant.Km_J, b.plant.Rm_J, b.plant.theta_max1, b.plant.theta_max2) == (
        4.42,
        2.82,
        1.047,
        -2.61,
    )
    assert (b.plant.ks1_J, b.plant.ks2_J, b.plant.b1, b.plant.b2) == (1.188, 0.846, 0.65, 0.65)
    assert (b.controller.d, b.controller.Tr, b.controller.s1, b.controller.s2) == (0.5, 0.3, -3, -4)


def test_mapping_round_trip_and_defaults() -> None:
    parameter_set = parameter_set_from_mapping(TABLE_1A)
    assert parameter_set.plant == PRESETS["table-1a"].plant
    assert parameter_set.plant.Ta == 0.036
    assert parameter_set.controller == AngleControllerParameters(d=0.5, Tr=0.3, s1=-3.0, s2=-4.0)
    mapping = parameter_set_to_mapping(parameter_set)
    assert parameter_set_from_mapping(mapping) == parameter_set


def test_parameter_sets_are_frozen() -> None:
    with pytest.raises(FrozenInstanceError):
        PRESETS["table-1a"].plant.a = 0.5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("a", 1.0),
        ("a", -0.01),
        ("b1", 1.0),
        ("b2", -0.1),
        ("theta_max1", 0.0),
        ("theta_max1", -0.2),
        ("theta_max2", 0.0),
        ("theta_max2", 0.3),
        ("Km_J", 0.0),
        ("Rm_J", -1.0),
        ("ks1_J", 0.0),
        ("ks2_J", -2.0),
        ("Ta", 0.0),
        ("Km_J", math.nan),
        ("Rm_J", math.inf),
        ("a", "0.5"),
        ("b1", True),
    ],
)
def test_out_of_range_plant_field_is_rejected_by_name(field: str, value: object) -> None:
    with pytest.raises(ParameterError) as error:
        parameter_set_from_mapping(TABLE_1A | {field: value})
    assert error.value.field == field


@pytest.mark.parametrize(
    ("field", "value"),
    [("d", 0.0), ("d", 1.0), ("Tr", 0.0), ("Tr", -0.3), ("s1", 0.0), ("s2", 3.0)],
)
def test_out_of_range_controller_field_is_rejected_by_name(field: str, value: float) -> None:
    with pytest.raises(ParameterError) as error:
        parameter_set_from_mapping(TABLE_1A | {field: value})
    assert error.value.field == field


def test_unknown_field_is_rejected_by_name() -> None:
    with pytest.raises(ParameterError) as error:
        parameter_set_from_mapping(TABLE_1A | {"Km": 4.0})
    assert error.value.field == "Km"
    assert "unknown field" in str(error.value)


def test_missing_field_is_rejected_by_name() -> None:
    data = dict(TABLE_1A)
    del data["ks2_J"]
    with pytest.raises(ParameterError) as error:
        parameter_set_from_mapping(data)
    assert error.value.field == "ks2_J"


def test_torque_factors_have_the_signs_of_sec_3a() -> None:
    plant: PlantParameters = PRESETS["table-1a"].plant
    for theta in (-1.5, -0.5, 0.0, 0.5):
        assert plant.f1(theta) > 0.0 > plant.f2(theta)
    assert plant.f1(0.0) == pytest.approx(4.84 * 0.52)
    assert plant.f2(0.0) == pytest.approx(2.357 * -1.57)
