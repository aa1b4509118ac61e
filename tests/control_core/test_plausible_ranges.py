"""Plausible physical values: each bound accepts its edge and refuses the next float beyond it,
naming the field and the allowed range; the cross-field rules hold."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest

from control_core.errors import ParameterError
from control_core.parameters import PRESETS, PlantParameters
from control_core.plausible_ranges import (
    PLANT_RANGES,
    check_plausible_calibration,
    check_plausible_parameter_set,
    check_plausible_plant,
    check_range_of_motion,
)
from control_core.signals import SAMPLE_PERIOD_S

TABLE_1B = PRESETS["table-1b"].plant
# A slack plant for the lower bound of Rm_J: Rm_J > Ta·Km_J must not be what refuses it.
SLACK = replace(TABLE_1B, Km_J=0.5)

# (field, lowest accepted, highest accepted) of the model (docs/physiological-bounds.md).
PLANT_EDGES = [
    ("Km_J", 0.4015, 44.2),
    ("Rm_J", 0.128, 28.2),
    ("ks1_J", 0.0846, 48.4),
    ("ks2_J", 0.0846, 48.4),
    ("theta_max1", 0.1, math.pi),
    ("theta_max2", -math.pi, -0.1),
    ("a", 0.01 / (0.01 + SAMPLE_PERIOD_S), 0.3 / (0.3 + SAMPLE_PERIOD_S)),
    ("b1", 0.0, math.exp(-SAMPLE_PERIOD_S / 1.0)),
    ("b2", 0.0, math.exp(-SAMPLE_PERIOD_S / 1.0)),
]


def _refusal(check: Any, *args: Any) -> ParameterError:
    with pytest.raises(ParameterError) as info:
        check(*args)
    return info.value


def test_both_table_i_parameter_sets_are_plausible() -> None:
    for parameter_set in PRESETS.values():
        assert check_plausible_parameter_set(parameter_set) is parameter_set


def test_the_documented_edges_are_the_data() -> None:
    for name, low, high in PLANT_EDGES[:6]:
        assert PLANT_RANGES[name].low == pytest.approx(low, rel=1e-12)
        assert PLANT_RANGES[name].high == pytest.approx(high, rel=1e-12)


@pytest.mark.parametrize(("name", "low", "high"), PLANT_EDGES, ids=[e[0] for e in PLANT_EDGES])
def test_each_plant_bound_accepts_its_edge_and_refuses_beyond(
    name: str, low: float, high: float
) -> None:
    base = SLACK if name == "Rm_J" else TABLE_1B
    exact = {n: (PLANT_RANGES[n].low, PLANT_RANGES[n].high) for n in PLANT_RANGES}
    low, high = exact.get(name, (low, high))
    for edge, beyond in ((low, math.nextafter(low, -math.inf)), (high, math.nextafter(high, 1e9))):
        check_plausible_plant(replace(base, **{name: edge}))
        if name in ("a", "b1", "b2") and beyond < 0.0:
            continue  # the dataclass itself refuses a negative pole
        error = _refusal(check_plausible_plant, replace(base, **{name: beyond}))
        assert error.field == name
        assert f"{low:.4g} … {high:.4g}" in error.reason


@pytest.mark.parametrize("value", [1e308, 1e-9, 0.0361, 0.018])
def test_ta_other_than_the_station_period_is_refused_naming_both(value: float) -> None:
    error = _refusal(check_plausible_plant, replace(TABLE_1B, Ta=value))
    assert error.field == "Ta"
    assert f"{SAMPLE_PERIOD_S:g} s" in error.reason
    assert f"{value:g} s" in error.reason


def test_ta_may_be_a_configured_period() -> None:
    check_plausible_plant(replace(TABLE_1B, Ta=0.02), period_s=0.02)
    assert _refusal(check_plausible_plant, TABLE_1B, 0.02).field == "Ta"


def test_1e308_gains_and_angles_are_refused() -> None:
    for name in ("Km_J", "Rm_J", "ks1_J", "theta_max1"):
        assert _refusal(check_plausible_plant, replace(TABLE_1B, **{name: 1e308})).field == name


def test_the_discretised_arm_must_be_stable() -> None:
    """Rm_J > Ta·Km_J: Km_J = 44.2 needs Rm_J > 1.5912."""
    stiff = replace(TABLE_1B, Km_J=44.2)
    check_plausible_plant(replace(stiff, Rm_J=1.5913))
    error = _refusal(check_plausible_plant, replace(stiff, Rm_J=1.5911))
    assert error.field == "Rm_J"
    assert "1.5912" in error.reason


# --- calibrations ------------------------------------------------------------------------------

CURVE = {"shape": "raised_cosine", "threshold": 0.2, "saturation": 0.8, "lambda_max": 1.0}
"""max rc′ = λ_max·(π/2)/0.6 = 2.618: a stable gain is below 2/2.618 = 0.7639."""
CONTROLLER = {"gain": 0.5, "v_min": 0.1, "v_max": 1.0}
VALID = {"lambda_base": 0.02, "lambda_max": 0.9, "curve": CURVE, "controller": CONTROLLER}
LEVELS_ONLY = {"lambda_base": 0.02, "lambda_max": 0.9}
CURVE_ONLY = {**LEVELS_ONLY, "curve": CURVE}


def _with(base: dict[str, Any], path: str, value: float) -> dict[str, Any]:
    values = {key: dict(item) if isinstance(item, dict) else item for key, item in base.items()}
    *outer, name = path.split(".")
    (values[outer[0]] if outer else values)[name] = value
    return values


# (field, accepted, refused, the values around it): the bound's edge and just beyond it.
CALIBRATION_EDGES = [
    ("lambda_base", 0.0, -1e-12, VALID),
    ("lambda_max", 1.5, math.nextafter(1.5, 2.0), VALID),
    ("lambda_max", 0.0200001, 0.02, LEVELS_ONLY),  # > lambda_base
    ("noise_std", (0.9 - 0.02) / 5.0, 0.1761, VALID),  # a fifth of the λ range
    ("noise_std", 0.0, -1e-12, VALID),
    ("curve.threshold", 0.0, -1e-12, VALID),
    ("curve.saturation", 1.0, math.nextafter(1.0, 2.0), VALID),
    ("curve.saturation", 0.2000001, 0.2, CURVE_ONLY),  # > threshold
    ("curve.lambda_max", 1.5, math.nextafter(1.5, 2.0), CURVE_ONLY),
    ("controller.gain", 0.7639, 0.764, VALID),  # gain·max rc′ < 2
    ("controller.gain", 1e-9, 0.0, VALID),
    ("controller.v_max", 0.2000001, 0.2, VALID),  # above the threshold
    ("controller.v_min", 0.0, -1e-12, VALID),
]


@pytest.mark.parametrize(
    ("path", "accepted", "refused", "base"),
    CALIBRATION_EDGES,
    ids=[f"{e[0]}-{e[1]:g}" for e in CALIBRATION_EDGES],
)
def test_each_calibration_bound_accepts_its_edge_and_refuses_beyond(
    path: str, accepted: float, refused: float, base: dict[str, Any]
) -> None:
    check_plausible_calibration(_with(base, path, accepted))
    assert _refusal(check_plausible_calibration, _with(base, path, refused)).field == path


def test_the_gain_bound_without_a_curve_is_five() -> None:
    check_plausible_calibration({**LEVELS_ONLY, "controller": {"gain": 5.0}})
    error = _refusal(check_plausible_calibration, {**LEVELS_ONLY, "controller": {"gain": 5.01}})
    assert error.field == "controller.gain"
    assert "0 … 5" in error.reason
    huge = {**LEVELS_ONLY, "controller": {"gain": 1e308}}
    assert _refusal(check_plausible_calibration, huge).field == "controller.gain"


def test_negative_lambda_ranges_are_refused() -> None:
    error = _refusal(check_plausible_calibration, {"lambda_base": -0.5, "lambda_max": -0.1})
    assert error.field == "lambda_base"
    assert "0 … 1.5" in error.reason


# --- the clinician's range of motion ---------------------------------------------------------


def test_a_range_of_motion_lies_within_half_a_turn_around_rest() -> None:
    assert check_range_of_motion(-math.pi, math.pi) == (-math.pi, math.pi)
    assert check_range_of_motion(-1e-9, 1e-9) == (-1e-9, 1e-9)
    cases = [
        ((math.nextafter(-math.pi, -4.0), 1.0), "angle_min_rad"),
        ((-1.0, math.nextafter(math.pi, 4.0)), "angle_max_rad"),
        ((0.0, 1.0), "angle_min_rad"),
        ((-1.0, 0.0), "angle_max_rad"),
        ((0.1, 1.0), "angle_min_rad"),
    ]
    for (low, high), field in cases:
        assert _refusal(check_range_of_motion, low, high).field == field


def test_plant_parameters_alone_still_accept_other_models() -> None:
    """The dataclass is the model's algebra; plausibility is the station's separate check."""
    PlantParameters(1e3, 1e3, 3.0, -3.0, 1e3, 1e3, 0.5, 0.5, 0.5, Ta=0.001)
