"""The legends of the coded values a recording holds: code -> name and a short meaning.

One source for every reader of a recording: the live stream's schema message, the CSV
export's JSON sidecar and the HDF5 export's attributes all carry :func:`legends_document`.
Codes and names come from the frozen tables the recording writes with
(:data:`~control_core.pipeline.PHASE_CODES`, :data:`~control_core.pipeline.LINEARIZER_CASE_CODES`,
:data:`~control_core.pipeline.CALIBRATION_STEP_CODES`, :class:`~control_core.pipeline.Stage`,
:data:`~server.safety.supervisor.FAULT_CODES`); only the meanings are written here, and building
a legend fails if a member has none, so a new code cannot go unexplained. The supervisor's
state is sent as text (the stream's status messages), so its legend lists names only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

from control_core.calibration import Phase as CalibrationStep
from control_core.linearizing import LinearizerCase
from control_core.pipeline import (
    CALIBRATION_STEP_CODES,
    LINEARIZER_CASE_CODES,
    LINEARIZER_INACTIVE,
    PHASE_CODES,
    PipelinePhase,
    Stage,
)
from server.safety.supervisor import FAULT_CODES, FaultKind, SupervisorState

NO_FAULT = 0.0
"""The ``fault`` column before any fault since arming."""
NO_CALIBRATION_STEP = 0.0
"""The ``calibration_step`` column while no calibration procedure runs."""


@dataclass(frozen=True, slots=True)
class Code:
    """One coded value: the number recorded (or the text sent), its name and what it means."""

    code: float | str
    name: str
    meaning: str

    def to_json(self) -> dict[str, Any]:
        return {"code": self.code, "name": self.name, "meaning": self.meaning}


@dataclass(frozen=True, slots=True)
class Legend:
    """The codes of one kind of value and the recorded columns that hold them."""

    columns: tuple[str, ...]
    """The tick-record fields holding these codes (none: the value is sent as text)."""
    description: str
    codes: tuple[Code, ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "columns": list(self.columns),
            "description": self.description,
            "codes": [code.to_json() for code in self.codes],
        }


def _coded(
    table: Mapping[Any, float], meanings: Mapping[Any, str], *extra: Code
) -> tuple[Code, ...]:
    """``extra`` then every entry of ``table`` by code, with its meaning (KeyError if none)."""
    listed = [
        Code(code, str(getattr(key, "value", key)), meanings[key]) for key, code in table.items()
    ]
    return tuple(sorted([*extra, *listed], key=lambda entry: float(entry.code)))


_PHASE_MEANINGS = {
    PipelinePhase.REST: "no stimulation law: v ramps down to zero",
    PipelinePhase.LAMBDA_RANGE_CALIBRATION: "ramps a muscle's stimulation to find its λ range",
    PipelinePhase.LAMBDA_GAIN_TUNING: "step tests to tune a muscle's λ-controller gain",
    PipelinePhase.ANGLE_CONTROL: "closed-loop control of the joint angle to its reference",
    PipelinePhase.TORQUE_CONTROL: "closed-loop control of the muscles' torques",
    PipelinePhase.IDENTIFICATION: "angle control of an identification excitation",
}
_LINEARIZER_MEANINGS = {
    LinearizerCase.UNCONSTRAINED: "both muscles' desired torques are reachable as they are",
    LinearizerCase.CASE_1: "muscle 2 cannot relax enough: only muscle 1 is driven",
    LinearizerCase.CASE_2: "muscle 1 cannot relax enough: only muscle 2 is driven",
    LinearizerCase.CASE_3_1: "neither can relax enough, Td above both minima: only muscle 1",
    LinearizerCase.CASE_3_2: "neither can relax enough, otherwise: only muscle 2 is driven",
    LinearizerCase.OUT_OF_RANGE: "predicted angle outside the model's range: no inversion",
}
_CALIBRATION_STEP_MEANINGS = {
    CalibrationStep.BASELINE.value: "no stimulation: measuring the resting λ̂",
    CalibrationStep.RAMP_UP.value: "stimulation ramping up",
    CalibrationStep.RAMP_DOWN.value: "stimulation ramping down",
    CalibrationStep.STEP_TEST.value: "a step of the λ reference, measuring the response",
    CalibrationStep.DONE.value: "the procedure finished with a result",
    CalibrationStep.ABORTED.value: "the procedure stopped without a result",
    CalibrationStep.FITTING.value: "waiting for the fit of the recorded data",
}
_STAGE_MEANINGS = {
    Stage.IDLE: "at the phase's rest level (v = 0), or waiting",
    Stage.RAMP: "ramping towards the level the next law starts from",
    Stage.ACTIVE: "the phase's law drives the muscle",
}
_FAULT_MEANINGS = {
    FaultKind.STIMULATOR_ERROR: "the stimulator's update raised a device error",
    FaultKind.STIMULATOR_TIMEOUT: "the stimulator did not acknowledge within the tick",
    FaultKind.DEVICE_EVENT: "the stimulator reported an asynchronous error",
    FaultKind.SENSOR_ERROR: "a sensor read raised a device error",
    FaultKind.SENSOR_TIMEOUT: "no sensor data within the tick's budget",
    FaultKind.ANGLE_INVALID: "the angle source marked its sample invalid",
    FaultKind.ANGLE_STALE: "no newer angle sample for 2 ticks",
    FaultKind.ANGLE_FROZEN: "a bit-identical angle for 3 ticks while the sensor reports motion",
    FaultKind.ANGLE_OUT_OF_RANGE: "the angle left the subject's safe range",
    FaultKind.LAMBDA_INVALID: "no valid λ̂ of a muscle for 3 pulses",
    FaultKind.OVERRUNS: "3 control ticks in a row overran their period",
    FaultKind.HEARTBEAT_LOST: "the session's heartbeat timeout passed without a heartbeat",
    FaultKind.EMERGENCY_STOP: "an emergency stop (UI or API)",
    FaultKind.SHUTDOWN: "the runtime stopped (signal, server shutdown, end of a run)",
    FaultKind.RUNTIME_ERROR: "the tick itself raised an error",
    FaultKind.FRAMES_MISSING: "no stimulus-locked eEMG frame for 3 pulses in a row",
}
_SUPERVISOR_MEANINGS = {
    SupervisorState.DISARMED: "stimulation off; a clinician may arm",
    SupervisorState.ARMED: "stimulation allowed within the channel limits",
    SupervisorState.FAULTED: "a fault latched stimulation off; disarm, then re-arm",
}


def _names(members: type[Enum], meanings: Mapping[Any, str]) -> tuple[Code, ...]:
    return tuple(Code(member.value, member.value, meanings[member]) for member in members)


def _legends() -> dict[str, Legend]:
    return {
        "phase": Legend(
            ("phase", "phase_requested"),
            "what the pipeline does this tick (phase) and what the protocol asked for",
            _coded(PHASE_CODES, _PHASE_MEANINGS),
        ),
        "stage": Legend(
            ("stage1", "stage2"),
            "per muscle, where the phase's law stands",
            _coded({stage: float(stage.value) for stage in Stage}, _STAGE_MEANINGS),
        ),
        "linearizer_case": Legend(
            ("linearizer_case",),
            "which branch of the torque linearizer the desired torques fell into",
            _coded(
                LINEARIZER_CASE_CODES,
                _LINEARIZER_MEANINGS,
                Code(LINEARIZER_INACTIVE, "not_running", "the linearizer did not run this tick"),
            ),
        ),
        "calibration_step": Legend(
            ("calibration_step",),
            "the step of the running calibration or tuning procedure",
            _coded(
                CALIBRATION_STEP_CODES,
                _CALIBRATION_STEP_MEANINGS,
                Code(NO_CALIBRATION_STEP, "none", "no procedure runs"),
            ),
        ),
        "fault": Legend(
            ("fault",),
            "the first fault latched since arming (stimulation is off while one is latched)",
            _coded(FAULT_CODES, _FAULT_MEANINGS, Code(NO_FAULT, "none", "no fault since arming")),
        ),
        "supervisor_state": Legend(
            (),
            "the safety supervisor's state, sent as text in the live stream's status messages",
            _names(SupervisorState, _SUPERVISOR_MEANINGS),
        ),
    }


LEGENDS: dict[str, Legend] = _legends()
"""Every legend by name (built at import: a code without a meaning fails at once)."""


def legends_document() -> dict[str, Any]:
    """The JSON form every export and the live stream carry: ``{name: legend}``."""
    return {name: legend.to_json() for name, legend in LEGENDS.items()}


def column_legend(column: str) -> tuple[str, Legend] | None:
    """The legend (and its name) of the codes in tick-record field ``column``, if it is coded."""
    for name, legend in LEGENDS.items():
        if column in legend.columns:
            return name, legend
    return None
