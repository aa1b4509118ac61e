"""The numbers saved in recordings for enums are frozen: code -> name, whatever the enum order.

A recording saved today must read the same after any refactoring, so each table is pinned here
literally. Reordering an enum, inserting a member or renumbering a code fails this test; a new
member needs a new, unused code (and a line here).
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum
from typing import cast

import pytest

from control_core.linearizing import LinearizerCase
from control_core.pipeline import (
    CALIBRATION_STEP_CODES,
    LINEARIZER_CASE_CODES,
    PHASE_CODES,
    PipelinePhase,
    Stage,
)
from server.safety.supervisor import FAULT_CODES, FaultKind

FROZEN_FAULT_CODES = {
    1.0: "stimulator_error",
    2.0: "stimulator_timeout",
    3.0: "device_event",
    4.0: "sensor_error",
    5.0: "sensor_timeout",
    6.0: "angle_invalid",
    7.0: "angle_stale",
    8.0: "angle_frozen",
    9.0: "angle_out_of_range",
    10.0: "lambda_invalid",
    11.0: "overruns",
    12.0: "heartbeat_lost",
    13.0: "emergency_stop",
    14.0: "shutdown",
    15.0: "runtime_error",
    16.0: "frames_missing",
}
FROZEN_PHASE_CODES = {
    0.0: "rest",
    1.0: "lambda_range_calibration",
    2.0: "lambda_gain_tuning",
    3.0: "angle_control",
    4.0: "torque_control",
    5.0: "identification",
}
FROZEN_LINEARIZER_CASE_CODES = {
    0.0: "unconstrained",
    1.0: "case_1",
    2.0: "case_2",
    3.0: "case_3.1",
    4.0: "case_3.2",
    5.0: "out_of_range",
}
FROZEN_CALIBRATION_STEP_CODES = {
    1.0: "baseline",
    2.0: "ramp_up",
    3.0: "ramp_down",
    4.0: "step_test",
    5.0: "done",
    6.0: "aborted",
    7.0: "fitting",
}
FROZEN_STAGE_CODES = {0: "IDLE", 1: "RAMP", 2: "ACTIVE"}


def _by_code(table: Mapping[Enum | str, float]) -> dict[float, str]:
    return {code: cast(str, getattr(key, "value", key)) for key, code in table.items()}


@pytest.mark.parametrize(
    ("table", "members", "frozen"),
    [
        (FAULT_CODES, FaultKind, FROZEN_FAULT_CODES),
        (PHASE_CODES, PipelinePhase, FROZEN_PHASE_CODES),
        (LINEARIZER_CASE_CODES, LinearizerCase, FROZEN_LINEARIZER_CASE_CODES),
        (CALIBRATION_STEP_CODES, None, FROZEN_CALIBRATION_STEP_CODES),
    ],
    ids=["fault", "phase", "linearizer_case", "calibration_step"],
)
def test_every_saved_code_keeps_its_name(
    table: Mapping[Enum | str, float], members: type[Enum] | None, frozen: dict[float, str]
) -> None:
    assert _by_code(table) == frozen
    assert len(set(table.values())) == len(table)  # one name per code
    if members is not None:
        assert set(table) == set(members)  # every member is saved with its own code


def test_stage_values_are_explicit() -> None:
    assert {stage.value: stage.name for stage in Stage} == FROZEN_STAGE_CODES
