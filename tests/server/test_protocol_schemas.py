"""The typed protocol: parsing and checks naming the field, lazy references, the player."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from control_core.errors import ParameterError
from control_core.pipeline import PipelinePhase
from control_core.protocol import ProtocolPlayer
from server import protocol_schemas
from server.protocol_schemas import (
    EXAMPLE,
    MAX_PHASE_DURATION_S,
    MAX_PHASES,
    MAX_SAMPLES,
    ProtocolBody,
    StoredProfile,
    build_protocol,
    parse_protocol,
    resolve_profiles,
)

Ta = 0.036
RANGE = (-2.61, 1.047)


def _protocol(*phases: dict[str, Any]) -> dict[str, Any]:
    return {"phases": list(phases)}


def _angle(reference: object, duration_s: float = 100 * Ta) -> dict[str, Any]:
    return _protocol({"kind": "angle_control", "duration_s": duration_s, "reference": reference})


def _played(mapping: dict[str, Any], field: str = "theta_ref") -> list[float]:
    player = ProtocolPlayer(build_protocol(mapping, Ta, angle_range_rad=RANGE))
    values = []
    while (point := player.step(None)) is not None:
        values.append(getattr(point, field))
    return values


def test_timed_phases_play_for_their_duration_with_their_references() -> None:
    mapping = _protocol(
        {"kind": "rest", "duration_s": 0.36},
        {
            "kind": "angle_control",
            "duration_s": 1.0,
            "reference": {"shape": "steps", "levels_rad": [0.1, -0.1], "step_duration_s": 0.5},
            "Tcc_d": 0.05,
        },
        {"kind": "torque_control", "duration_s": 0.72, "Td": {"shape": "constant", "value": 0.2}},
    )
    player = ProtocolPlayer(build_protocol(mapping, Ta, angle_range_rad=RANGE))
    setpoints = []
    while (point := player.step(None)) is not None:
        setpoints.append(point)
    phases = [s.phase for s in setpoints]
    assert phases.count(PipelinePhase.REST) == 10
    assert phases.count(PipelinePhase.ANGLE_CONTROL) == 28
    assert phases.count(PipelinePhase.TORQUE_CONTROL) == 20
    angle = [s for s in setpoints if s.phase is PipelinePhase.ANGLE_CONTROL]
    assert [s.theta_ref for s in angle[:14]] == [0.1] * 14
    assert [s.theta_ref for s in angle[14:]] == [-0.1] * 14
    assert {s.Tcc_d for s in angle} == {0.05}
    assert {s.Td for s in setpoints if s.phase is PipelinePhase.TORQUE_CONTROL} == {0.2}
    assert player.failure is None


def test_a_procedure_ends_when_the_pipeline_says_done() -> None:
    mapping = _protocol(
        {"kind": "lambda_range_calibration", "muscle": 2}, {"kind": "rest", "duration_s": 0.072}
    )
    player = ProtocolPlayer(build_protocol(mapping, Ta))
    first = player.step(None)
    assert first is not None
    assert first.phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION
    assert first.muscle == 2
    busy = {"calibration_done": 0.0, "calibration_failed": 0.0}
    for _ in range(5):
        point = player.step(busy)
        assert point is not None
        assert point.phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION
    point = player.step(busy | {"calibration_done": 1.0})
    assert point is not None
    assert point.phase is PipelinePhase.REST


def test_a_failed_or_late_procedure_ends_the_protocol_with_a_reason() -> None:
    player = ProtocolPlayer(build_protocol(_protocol({"kind": "lambda_gain_tuning"}), Ta))
    player.step(None)
    assert player.step({"calibration_done": 0.0, "calibration_failed": 1.0}) is None
    assert player.failure is not None
    assert "lambda_gain_tuning failed" in player.failure

    mapping = _protocol({"kind": "lambda_gain_tuning", "timeout_s": 0.072})
    player = ProtocolPlayer(build_protocol(mapping, Ta))
    busy = {"calibration_done": 0.0, "calibration_failed": 0.0}
    assert player.step(None) is not None
    assert player.step(busy) is not None
    assert player.step(busy) is None
    assert player.failure is not None
    assert "time-out" in player.failure


def test_defaults_are_filled_in_and_the_example_parses() -> None:
    body = parse_protocol(
        _protocol({"kind": "lambda_gain_tuning"}, {"kind": "rest", "duration_s": 1})
    )
    assert body.model_dump(mode="json")["phases"][0] == {
        "kind": "lambda_gain_tuning",
        "muscle": None,
        "timeout_s": 60.0,
    }
    example = parse_protocol(EXAMPLE)
    assert [p.kind for p in example.phases][:3] == [
        "lambda_range_calibration",
        "lambda_gain_tuning",
        "angle_control",
    ]
    assert example.model_dump(mode="json")["phases"][2]["reference"]["levels_rad"] == [
        0.1, 0.0, -0.1, 0.0,
    ]  # fmt: skip


_MANY_SAMPLES = {
    "shape": "samples",
    "t_s": [k * Ta for k in range(MAX_SAMPLES)],
    "values_rad": [0.0] * MAX_SAMPLES,
}
_SINE = {"shape": "sine", "amplitude": 0.1, "frequency_hz": 1}


@pytest.mark.parametrize(
    ("mapping", "field"),
    [
        ({"steps": []}, "phases"),
        ({"phases": []}, "phases"),
        (_protocol({"kind": "sleep"}), "phases[0].kind"),
        (_protocol({"duration_s": 1}), "phases[0].kind"),
        (_protocol({"kind": "rest"}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": -1}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": 1e6}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": 1e308}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": "1"}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": True}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": 0.01}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": 1, "muscle": 1}), "phases[0].muscle"),
        (_protocol({"kind": "lambda_range_calibration", "muscle": 3}), "phases[0].muscle"),
        (_protocol({"kind": "lambda_gain_tuning", "timeout_s": 601}), "phases[0].timeout_s"),
        (_protocol({"kind": "angle_control", "duration_s": 1}), "phases[0].reference"),
        (_protocol({**_angle(0.1)["phases"][0], "Tcc_d": -0.1}), "phases[0].Tcc_d"),
        (_protocol({**_angle(0.1)["phases"][0], "Tcc_d": _SINE}), "phases[0].Tcc_d"),
        (_protocol({"kind": "torque_control", "duration_s": 1}), "phases[0].Td"),
        (
            _protocol(
                {"kind": "rest", "duration_s": 1},
                {"kind": "torque_control", "duration_s": 1, "Td": {**_SINE, "frequency_hz": 14}},
            ),
            "phases[1].Td.frequency_hz",
        ),
        (_protocol(*[{"kind": "rest", "duration_s": 1}] * (MAX_PHASES + 1)), "phases"),
        # 5 x 50 000 samples: more than the 200 000 levels and samples of a whole protocol
        (_protocol(*[_angle(_MANY_SAMPLES)["phases"][0]] * 5), "phases"),
    ],
)
def test_bad_protocols_name_the_field(mapping: dict[str, Any], field: str) -> None:
    with pytest.raises(ParameterError) as error:
        build_protocol(mapping, Ta, angle_range_rad=RANGE)
    assert error.value.field == field


@pytest.mark.parametrize(
    ("reference", "field"),
    [
        (2.0, ""),
        ("0.1", ""),
        (True, ""),
        ({"shape": "square"}, ""),
        ({"profile": "fig7"}, ""),
        ({"shape": "constant"}, ".value_rad"),
        ({"shape": "constant", "value": 0.1}, ".value_rad"),
        ({"shape": "constant", "value_rad": 0.1, "unit": "rad"}, ".unit"),
        ({"shape": "steps", "levels_rad": [], "step_duration_s": 1}, ".levels_rad"),
        ({"shape": "steps", "levels_rad": [0, "x"], "step_duration_s": 1}, ".levels_rad[1]"),
        ({"shape": "steps", "levels_rad": [0] * 1001, "step_duration_s": 1}, ".levels_rad"),
        ({"shape": "steps", "levels_rad": [0], "step_duration_s": 0}, ".step_duration_s"),
        ({"shape": "steps", "levels_rad": [0], "step_duration_s": 1e6}, ".step_duration_s"),
        ({"shape": "samples", "t_s": [0, 0], "values_rad": [0, 0]}, ".t_s"),
        ({"shape": "samples", "t_s": [0, 1], "values_rad": [0]}, ".values_rad"),
        ({"shape": "sine", "amplitude_rad": math.nan, "frequency_hz": 1}, ".amplitude_rad"),
        ({"shape": "sine", "amplitude_rad": 0.1, "frequency_hz": 20}, ".frequency_hz"),
        ({"shape": "sine", "amplitude_rad": 2, "frequency_hz": 1}, ""),
        (
            {"shape": "trapezoid", "low_rad": 0, "high_rad": 0.1, "rise_s": 0, "hold_s": 0,
             "fall_s": 0},
            "",
        ),
    ],
)  # fmt: skip
def test_bad_references_name_the_field(reference: object, field: str) -> None:
    with pytest.raises(ParameterError) as error:
        build_protocol(_angle(reference), Ta, angle_range_rad=RANGE)
    assert error.value.field == "phases[0].reference" + field


T = np.arange(100) * Ta


@pytest.mark.parametrize(
    ("reference", "expected"),
    [
        (0.3, np.full(100, 0.3)),
        ({"shape": "constant", "value_rad": 0.3}, np.full(100, 0.3)),
        (
            {"shape": "steps", "levels_rad": [0.1, 0.2], "step_duration_s": 0.36},
            np.where(T < 0.36 - 1e-9, 0.1, 0.2),
        ),
        (
            {"shape": "sine", "amplitude_rad": 0.2, "frequency_hz": 0.5, "offset_rad": 0.1},
            0.1 + 0.2 * np.sin(np.pi * T),
        ),
        (
            {"shape": "sine", "amplitude_rad": 0.2, "frequency_hz": 0.5, "start_s": 1.0},
            np.where(T < 1.0, 0.0, 0.2 * np.sin(np.pi * (T - 1.0))),
        ),
        (
            {"shape": "ramp", "start_rad": 0, "end_rad": 0.5, "ramp_duration_s": 1.8,
             "start_s": 0.9},
            0.5 * np.clip((T - 0.9) / 1.8, 0, 1),
        ),
        (
            {"shape": "samples", "t_s": [0, 1, 2], "values_rad": [0.5, 0.6, 0.7]},
            np.select([T < 1 - 1e-9, T < 2 - 1e-9], [0.5, 0.6], 0.7),
        ),
    ],
)  # fmt: skip
def test_reference_shapes_are_evaluated_per_tick(reference: object, expected: np.ndarray) -> None:
    np.testing.assert_allclose(_played(_angle(reference)), expected, atol=1e-12)


def test_trapezoid_repeats_then_rests_at_low() -> None:
    trapezoid = {
        "shape": "trapezoid",
        "low_rad": -0.1,
        "high_rad": 0.4,
        "rise_s": 0.36,
        "hold_s": 0.36,
        "fall_s": 0.36,
        "rest_s": 0.72,
        "repetitions": 2,
    }
    values = np.array(_played(_angle(trapezoid, duration_s=150 * Ta)))
    assert values[0] == -0.1
    assert values[15] == 0.4  # 0.54 s: holding
    assert values[5] == pytest.approx(-0.1 + 0.5 * 5 / 10)  # rising
    np.testing.assert_allclose(values[:50], values[50:100], atol=1e-12)  # period 1.8 s
    assert set(values[100:]) == {-0.1}  # after two repetitions


def test_torque_references_use_plain_names_and_the_same_shapes() -> None:
    mapping = _protocol(
        {
            "kind": "torque_control",
            "duration_s": 10 * Ta,
            "Td": {"shape": "ramp", "start": 0.0, "end": 0.36, "ramp_duration_s": 0.36},
            "Tcc_d": {"shape": "steps", "levels": [0.0, 0.1], "step_duration_s": 5 * Ta},
        }
    )
    np.testing.assert_allclose(_played(mapping, "Td"), np.arange(10) * Ta, atol=1e-12)
    assert _played(mapping, "Tcc_d") == [0.0] * 5 + [0.1] * 5
    with pytest.raises(ParameterError) as error:
        build_protocol(
            _protocol({**mapping["phases"][0], "Td": {"shape": "constant", "value_rad": 1}}), Ta
        )
    assert error.value.field == "phases[0].Td.value"


@pytest.mark.parametrize(
    ("reference", "reach"),
    [
        ({"shape": "steps", "levels_rad": [0.0, 1.1], "step_duration_s": 3600.0}, "1.1"),
        ({"shape": "sine", "offset_rad": 0.9, "amplitude_rad": 0.2, "frequency_hz": 1e-4}, "1.1"),
        ({"shape": "ramp", "start_rad": 0, "end_rad": -2.7, "ramp_duration_s": 1e4}, "-2.7"),
        ({"shape": "samples", "t_s": [0, 3000], "values_rad": [0, 1.2]}, "1.2"),
    ],
)
def test_angles_are_checked_on_their_bounds_even_late_in_a_long_phase(
    reference: dict[str, Any], reach: str
) -> None:
    """A value the phase reaches only after hours is refused without sampling the phase."""
    with pytest.raises(ParameterError, match=f"reaches .*{reach}") as error:
        build_protocol(_angle(reference, MAX_PHASE_DURATION_S), Ta, angle_range_rad=RANGE)
    assert error.value.field == "phases[0].reference"


def test_a_long_phase_holds_no_samples() -> None:
    protocol = build_protocol(_angle(0.1, MAX_PHASE_DURATION_S), Ta, angle_range_rad=RANGE)
    phase = protocol.phases[0]
    assert phase.ticks == round(MAX_PHASE_DURATION_S / Ta) == 400_000
    assert phase.theta_ref is not None
    assert phase.theta_ref.bounds() == (0.1, 0.1)


def test_stored_profiles_are_replaced_by_their_shapes() -> None:
    stored = {"shape": "steps", "levels_rad": [0.0, 0.2], "step_duration_s": 1.0}
    asked: list[tuple[str, int | None, str, str]] = []

    def lookup(reference: StoredProfile, signal: str, field: str) -> tuple[int, dict[str, Any]]:
        asked.append((reference.profile, reference.version, signal, field))
        return 3, stored

    body, sources = resolve_profiles(
        parse_protocol(
            _protocol(
                {"kind": "rest", "duration_s": 1},
                {"kind": "angle_control", "duration_s": 2, "reference": {"profile": "fig7"}},
            )
        ),
        lookup,
    )
    assert asked == [("fig7", None, "theta_ref", "phases[1].reference")]
    assert sources == {"phases[1].reference": {"name": "fig7", "version": 3}}
    assert body.model_dump(mode="json")["phases"][1]["reference"] == stored
    assert _played(body.model_dump(mode="json"))[-1] == 0.2


def test_every_example_in_the_schema_is_accepted() -> None:
    definitions = ProtocolBody.model_json_schema()["$defs"]
    with_examples = {name: d["examples"] for name, d in definitions.items() if "examples" in d}
    assert len(with_examples) == 6 + 2 * 6  # the phases, the angle and the torque shapes
    for name, examples in with_examples.items():
        model = getattr(protocol_schemas, name)
        for example in examples:
            model.model_validate(example)
    build_protocol(
        {"phases": [p for p in EXAMPLE["phases"] if "profile" not in str(p)]},
        Ta,
        angle_range_rad=RANGE,
    )
