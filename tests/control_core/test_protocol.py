"""Protocols: validation naming the field, and the setpoints of each tick."""

from __future__ import annotations

import numpy as np
import pytest

from control_core.errors import ParameterError
from control_core.pipeline import PipelinePhase
from control_core.protocol import ProtocolPlayer, protocol_from_mapping
from control_core.references import profile

Ta = 0.036
RANGE = (-2.61, 1.047)


def _protocol(*phases: dict) -> dict:
    return {"phases": list(phases)}


def test_timed_phases_play_for_their_duration_with_their_references() -> None:
    mapping = _protocol(
        {"kind": "rest", "duration_s": 0.36},
        {
            "kind": "angle_control",
            "duration_s": 1.0,
            "reference": {"shape": "steps", "levels": [0.1, -0.1], "step_s": 0.5},
            "Tcc_d": 0.05,
        },
        {"kind": "torque_control", "duration_s": 0.72, "Td": {"shape": "constant", "value": 0.2}},
    )
    player = ProtocolPlayer(protocol_from_mapping(mapping, Ta, angle_range_rad=RANGE))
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
    assert player.failure is None


def test_a_procedure_ends_when_the_pipeline_says_done() -> None:
    mapping = _protocol(
        {"kind": "lambda_range_calibration", "muscle": 2}, {"kind": "rest", "duration_s": 0.072}
    )
    player = ProtocolPlayer(protocol_from_mapping(mapping, Ta))
    first = player.step(None)
    assert first.phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION
    assert first.muscle == 2
    busy = {"calibration_done": 0.0, "calibration_failed": 0.0}
    for _ in range(5):
        assert player.step(busy).phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION
    assert player.step(busy | {"calibration_done": 1.0}).phase is PipelinePhase.REST


def test_a_failed_or_late_procedure_ends_the_protocol_with_a_reason() -> None:
    player = ProtocolPlayer(protocol_from_mapping(_protocol({"kind": "lambda_gain_tuning"}), Ta))
    player.step(None)
    assert player.step({"calibration_done": 0.0, "calibration_failed": 1.0}) is None
    assert "lambda_gain_tuning failed" in player.failure

    mapping = _protocol({"kind": "lambda_gain_tuning", "timeout_s": 0.072})
    player = ProtocolPlayer(protocol_from_mapping(mapping, Ta))
    busy = {"calibration_done": 0.0, "calibration_failed": 0.0}
    assert player.step(None) is not None
    assert player.step(busy) is not None
    assert player.step(busy) is None
    assert "time-out" in player.failure


@pytest.mark.parametrize(
    ("mapping", "field"),
    [
        ({"steps": []}, "phases"),
        ({"phases": []}, "phases"),
        (_protocol({"kind": "sleep"}), "phases[0].kind"),
        (_protocol({"kind": "rest"}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": -1}), "phases[0].duration_s"),
        (_protocol({"kind": "rest", "duration_s": 1, "muscle": 1}), "phases[0].muscle"),
        (_protocol({"kind": "lambda_range_calibration", "muscle": 3}), "phases[0].muscle"),
        (_protocol({"kind": "angle_control", "duration_s": 1}), "phases[0].reference"),
        (
            _protocol({"kind": "angle_control", "duration_s": 1, "reference": 2.0}),
            "phases[0].reference",
        ),
        (
            _protocol({"kind": "angle_control", "duration_s": 1, "reference": 0.1, "Tcc_d": -0.1}),
            "phases[0].Tcc_d",
        ),
        (_protocol({"kind": "torque_control", "duration_s": 1}), "phases[0].Td"),
        (
            _protocol(
                {"kind": "rest", "duration_s": 1},
                {
                    "kind": "torque_control",
                    "duration_s": 1,
                    "Td": {"shape": "sine", "amplitude": 1},
                },
            ),
            "phases[1].Td.frequency_hz",
        ),
    ],
)
def test_bad_protocols_name_the_field(mapping: dict, field: str) -> None:
    with pytest.raises(ParameterError) as error:
        protocol_from_mapping(mapping, Ta, angle_range_rad=RANGE)
    assert error.value.field == field


T = np.arange(100) * Ta


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ({"shape": "constant", "value": 0.3}, np.full(100, 0.3)),
        ({"shape": "steps", "levels": [1, 2], "step_s": 0.36}, np.where(T < 0.36 - 1e-9, 1.0, 2.0)),
        (
            {"shape": "sine", "amplitude": 2, "frequency_hz": 0.5, "offset": 1},
            1 + 2 * np.sin(np.pi * T),
        ),
        (
            {"shape": "ramp", "start": 0, "end": 1, "duration_s": 1.8, "start_s": 0.9},
            np.clip((T - 0.9) / 1.8, 0, 1),
        ),
        (
            {"shape": "samples", "t": [0, 1, 2], "values": [5, 6, 7]},
            np.select([T < 1 - 1e-9, T < 2 - 1e-9], [5.0, 6.0], 7.0),
        ),
    ],
)
def test_profile_shapes(spec: dict, expected: np.ndarray) -> None:
    np.testing.assert_allclose(profile("r", spec, T), expected, atol=1e-12)


def test_trapezoid_repeats_with_its_period() -> None:
    spec = {
        "shape": "trapezoid",
        "level": 1,
        "rise_s": 0.36,
        "hold_s": 0.36,
        "fall_s": 0.36,
        "period_s": 1.8,
    }
    values = profile("r", spec, T)
    assert values[0] == 0.0
    assert values[15] == 1.0  # 0.54 s: holding
    np.testing.assert_allclose(values[:50], values[50:], atol=1e-12)  # period 50 samples


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        ({"shape": "square"}, "r.shape"),
        ({"shape": "constant"}, "r.value"),
        ({"shape": "constant", "value": 1, "unit": "rad"}, "r.unit"),
        ({"shape": "steps", "levels": [], "step_s": 1}, "r.levels"),
        ({"shape": "steps", "levels": [1, "x"], "step_s": 1}, "r.levels[1]"),
        ({"shape": "steps", "levels": [1], "step_s": 0}, "r.step_s"),
        ({"shape": "samples", "t": [0, 0], "values": [1, 2]}, "r.t"),
        ({"shape": "samples", "t": [0, 1], "values": [1]}, "r.values"),
        ({"shape": "sine", "amplitude": float("nan"), "frequency_hz": 1}, "r.amplitude"),
    ],
)
def test_bad_profiles_name_the_field(spec: dict, field: str) -> None:
    with pytest.raises(ParameterError) as error:
        profile("r", spec, T)
    assert error.value.field == field


def test_angle_references_must_stay_inside_the_workspace() -> None:
    mapping = _protocol({"kind": "angle_control", "duration_s": 1, "reference": 1.2})
    with pytest.raises(ParameterError, match="strictly within"):
        protocol_from_mapping(mapping, Ta, angle_range_rad=RANGE)
