"""Closed-loop sessions on the virtual subject, with a virtual clock (as fast as possible).

The station as it runs with a person, with simulated devices: the subject's rig (a Stimulator,
EmgAmplifier and AngleSource) under the runtime the station itself assembles
(:func:`~server.runtime.assembly.assemble_runtime`: the stimulation guard, the safety
supervisor and its fault latch, the :class:`ControlPipeline`), playing a protocol on a virtual
clock. The default protocol is the
therapist's: λ-range calibration and λ-gain tuning of both muscles, optionally an
identification phase, then angle control of steps and a slow sine within the subject's range,
with a co-contraction change, then rest.

Which model the linearizer and the angle controller use is the run's choice
(:class:`ModelChoice`): ``identified`` starts from Table I(b), the one model a station has for a
new patient, and after each identification phase controls with the model identified there (as
a clinician who activates it would); ``truth`` is the virtual subject's own parameters (an
oracle, for studies); a preset or a parameter set is used throughout.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from control_core.identification import IdentificationResult, identify_model
from control_core.parameters import (
    PRESETS,
    AngleControllerParameters,
    ParameterSet,
    PlantParameters,
)
from control_core.pipeline import (
    PHASE_CODES,
    PipelineConfig,
    PipelinePhase,
    PipelineResults,
)
from control_core.protocol import Protocol, ProtocolPhase
from control_core.signals import SAMPLE_PERIOD_S
from devices.simulated import SubjectConfig, VirtualSubject
from devices.simulated.rig import SimulatedRig
from server.identification_output import (
    OPTIONAL_COLUMNS,
    REQUIRED_COLUMNS,
    SelectedRows,
    select_rows,
)
from server.protocol_schemas import build_protocol
from server.runtime.assembly import RuntimePlan, assemble_runtime, start_devices
from server.runtime.clock import VirtualClock
from server.runtime.runtime import ControlRuntime, RuntimeOptions
from server.runtime.tick import TICK_FIELDS, StationDevices
from server.safety.limits import ChannelLimits
from server.safety.supervisor import SupervisorConfig

TARGET_LAMBDA_POLE = 0.65
"""Pole b_i of the closed λ-loops the tuning places, and so the b_i of the linearizer's model:
Table I(b), the value identified on the paper's subject."""

SIMULATION_CHANNEL_LIMITS = ChannelLimits(
    max_current_mA=25.0,
    max_pulse_width_us=500.0,
    max_charge_nC=10_000.0,
    max_current_slew_mA_per_pulse=5.0,
    max_pulse_width_slew_us_per_pulse=50.0,
)
"""Clinician limits used for the virtual subject: above the default charge map's 20 mA x
0-500 µs (so the guard never hides a controller problem), slew 5 mA and 50 µs per pulse."""

TRUTH_FIELDS = ("true_T", "true_Tcc", "true_lambda1", "true_lambda2", "fitness1", "fitness2")
"""The subject's hidden state, recorded beside the station's signals (simulation only)."""

SUPERVISOR_FIELDS = ("armed", "fault")
"""Whether stimulation was armed when the tick sent, and the supervisor's fault code
(:data:`~server.safety.supervisor.FAULT_CODES`, 0 = none)."""

SIMULATION_CLINICIAN = "simulation"
"""Who arms a simulated session (the supervisor's arming names a clinician)."""


IDENTIFIED = "identified"
TRUTH = "truth"
INITIAL_MODEL = "table-1b"
"""The model an ``identified`` run controls with until its first identification."""


@dataclass(frozen=True, slots=True)
class ModelChoice:
    """What the controller uses: ``fixed`` throughout, or (``fixed`` None) Table I(b) until
    an identification phase, then the model identified there."""

    name: str
    fixed: ParameterSet | None

    @property
    def identifies(self) -> bool:
        return self.fixed is None

    def initial(self) -> ParameterSet:
        return PRESETS[INITIAL_MODEL] if self.fixed is None else self.fixed


def model_choice(
    subject: SubjectConfig, name: str, parameters: ParameterSet | None = None
) -> ModelChoice:
    """``identified``, ``truth`` (:func:`true_parameters` of ``subject``), a preset name, or
    ``parameters`` (a parameter file, named ``name``)."""
    if parameters is not None:
        return ModelChoice(name, parameters)
    if name == IDENTIFIED:
        return ModelChoice(name, None)
    if name == TRUTH:
        return ModelChoice(name, true_parameters(subject))
    return ModelChoice(name, PRESETS[name])


def simulation_plan(
    subject: SubjectConfig,
    channels: tuple[int, int],
    supervisor_config: SupervisorConfig | None = None,
    parameters: ParameterSet | None = None,
) -> RuntimePlan:
    """The runtime plan of a station on ``subject``: the model ``parameters`` (default: the
    subject's truth, :func:`true_parameters`), the simulation's clinician limits on
    ``channels`` and ``supervisor_config`` (default: :meth:`SupervisorConfig.for_plant` of the
    model)."""
    if parameters is None:
        parameters = true_parameters(subject)
    return RuntimePlan(
        PipelineConfig(parameters=parameters),
        dict.fromkeys(channels, SIMULATION_CHANNEL_LIMITS),
        supervisor_config or SupervisorConfig.for_plant(parameters.plant),
    )


def true_parameters(subject: SubjectConfig) -> ParameterSet:
    """The virtual subject's own model in Table I form: an oracle no station has.

    What a perfect identification would find for this subject at zero co-contraction: its
    mechanics and torque factors, the calcium pole a, and b_i = the λ-loop pole the tuning
    places. Fatigue, drift, friction and the co-contraction dependence stay unmodelled. It is
    the truth the identification is judged against, and ``--model truth`` of a simulation.
    """
    mechanics = subject.mechanics
    plant = PlantParameters(
        Km_J=mechanics.Km_J_s2,
        Rm_J=mechanics.Rm_J_s,
        theta_max1=subject.muscle1.theta_max_rad,
        theta_max2=subject.muscle2.theta_max_rad,
        ks1_J=subject.muscle1.ks_J_s2,
        ks2_J=subject.muscle2.ks_J_s2,
        a=subject.activation.a,
        b1=TARGET_LAMBDA_POLE,
        b2=TARGET_LAMBDA_POLE,
    )
    return ParameterSet(plant, AngleControllerParameters())


def reachable_angles(plant: PlantParameters, recruitment: float = 1.0) -> tuple[float, float]:
    """The angles each muscle alone can hold at ``recruitment`` (eq. 6 at rest, eq. 9)."""
    k1 = recruitment * plant.ks1_J
    k2 = recruitment * plant.ks2_J
    return (k2 * plant.theta_max2 / (plant.Km_J + k2), k1 * plant.theta_max1 / (plant.Km_J + k1))


IDENTIFICATION_SEGMENT_S = 10.0
"""Each of the default identification's six segments: 60 s in all, a fit part of 42 s."""


def default_protocol(
    plant: PlantParameters, duration_s: float, *, identify: bool = False
) -> dict[str, Any]:
    """Calibrate and tune both muscles, rest 3 s, optionally identify (60 s, then 3 s of
    rest), then angle control, then 2 s of rest.

    Angle control fills ``duration_s`` but for about 14 s of procedures, the identification
    and the rests (at least 12 s): steps to ±A and a slow sine of amplitude A (A = 60 % of what
    the weaker direction holds at half recruitment, at most 0.1 rad), with the co-contraction
    raised from 0 to 0.1 halfway. The identification is the phase's default PRBS.
    """
    low, high = reachable_angles(plant, recruitment=0.5)
    amplitude = round(min(0.1, 0.6 * high, -0.6 * low), 3)
    identification: list[dict[str, Any]] = []
    if identify:
        identification = [
            {"kind": "identification", "segment_s": IDENTIFICATION_SEGMENT_S},
            {"kind": "rest", "duration_s": 3.0},
        ]
    overhead_s = 19.0 + (6 * IDENTIFICATION_SEGMENT_S + 3.0 if identify else 0.0)
    control_s = max(duration_s - overhead_s, 12.0)
    steps_s = control_s / 2.0
    step_s = steps_s / 6.0
    return {
        "phases": [
            {"kind": "lambda_range_calibration", "timeout_s": 30.0},
            {"kind": "lambda_gain_tuning", "timeout_s": 30.0},
            # The calibration ramps swing the arm: let it come back before controlling it.
            {"kind": "rest", "duration_s": 3.0},
            *identification,
            {
                "kind": "angle_control",
                "duration_s": control_s,
                "reference": _steps_then_sine(amplitude, step_s, steps_s),
                "Tcc_d": {
                    "shape": "ramp",
                    "start": 0.0,
                    "end": 0.1,
                    "start_s": steps_s,
                    "ramp_duration_s": 1.0,
                },
            },
            {"kind": "rest", "duration_s": 2.0},
        ]
    }


def _steps_then_sine(amplitude: float, step_s: float, steps_s: float) -> dict[str, Any]:
    levels = [0.0, amplitude, 0.0, -amplitude, 0.0, amplitude / 2.0]
    times = [i * step_s for i in range(len(levels))]
    # The sine (period 20 s) starts from 0 after the steps, sampled finely enough to be smooth.
    sine_t = np.arange(steps_s, steps_s * 2.0, SAMPLE_PERIOD_S)
    sine = amplitude * np.sin(2.0 * math.pi * 0.05 * (sine_t - steps_s))
    return {
        "shape": "samples",
        "t_s": times + [float(x) for x in sine_t],
        "values_rad": levels + [float(x) for x in sine],
    }


@dataclass(frozen=True, slots=True)
class SessionIdentification:
    """What an identification phase of a simulated session found, and from which rows."""

    result: IdentificationResult
    rows: SelectedRows
    applied: bool
    """Whether the controller used it for the rest of the session."""


@dataclass(frozen=True, slots=True)
class SessionResult:
    """Every tick of a simulated session, the procedures' results and how it ended."""

    columns: dict[str, np.ndarray]
    phases: list[str]
    results: PipelineResults
    failure: str | None
    subject: SubjectConfig
    pipeline_config: PipelineConfig
    model: str = TRUTH
    """The :class:`ModelChoice` the controller used."""
    identifications: tuple[SessionIdentification, ...] = ()


def session_protocol(
    subject: SubjectConfig,
    mapping: Mapping[str, Any] | None,
    duration_s: float,
    *,
    model: ParameterSet | None = None,
    identify: bool = False,
) -> Protocol:
    """The validated protocol for ``subject``: ``mapping``, or :func:`default_protocol` (with
    an identification phase if ``identify``); its angles strictly inside the supervisor's safe
    range for ``model`` (default: the subject's truth), as on the server."""
    plant = (model or true_parameters(subject)).plant
    if mapping is None:
        mapping = default_protocol(plant, duration_s, identify=identify)
    return build_protocol(
        mapping, plant.Ta, angle_range_rad=SupervisorConfig.for_plant(plant).angle_range_rad
    )


def _parts(protocol: Protocol) -> list[tuple[ProtocolPhase, ...]]:
    """The protocol cut after each identification phase (the model may change there)."""
    parts: list[tuple[ProtocolPhase, ...]] = []
    current: list[ProtocolPhase] = []
    for phase in protocol.phases:
        current.append(phase)
        if phase.kind is PipelinePhase.IDENTIFICATION:
            parts.append(tuple(current))
            current = []
    if current:
        parts.append(tuple(current))
    return parts


def _identify(runtime: ControlRuntime, first_row: int, n_rows: int) -> SessionIdentification:
    """The model identified on the identification rows among ``first_row`` .. ``n_rows`` of
    the runtime's ring."""
    ring = runtime.ring
    rows = ring.read(0).rows[first_row:n_rows]
    columns = {name: rows[:, ring.column(name)] for name in REQUIRED_COLUMNS + OPTIONAL_COLUMNS}
    selected = select_rows("the simulated session", columns, phases=rows[:, ring.column("phase")])
    selected = SelectedRows(selected.record, first_row + selected.first_row)
    return SessionIdentification(identify_model(selected.record), selected, applied=False)


def run_session(
    subject: SubjectConfig,
    *,
    seed: int,
    eemg_mode: str = "raw",
    protocol: Protocol | None = None,
    duration_s: float = 90.0,
    model: ModelChoice | None = None,
    progress: Callable[[int], None] | None = None,
) -> SessionResult:
    """Run ``protocol`` (default: :func:`default_protocol`) on a new virtual subject, the
    controller on ``model`` (default: ``truth``).

    The session ends when the protocol does, or after ``duration_s`` of simulated time.
    ``progress`` is called with the number of ticks done, every tick. A fault latches
    stimulation off as in the clinic and the session goes on unstimulated (columns
    ``armed`` and ``fault``). After each identification phase its rows are identified; an
    ``identified`` model then controls with the result (re-armed, the calibrations kept), or
    the session ends there if the result is not a plausible model (``failure`` says why).
    """
    model = model or model_choice(subject, TRUTH)
    protocol = protocol or session_protocol(subject, None, duration_s, model=model.initial())
    rig = SimulatedRig(VirtualSubject(subject, seed, eemg_mode))
    devices = StationDevices(rig.stimulator, rig.emg, rig.angle)
    plan = simulation_plan(subject, devices.channels, parameters=model.initial())
    period_s = plan.config.parameters.plant.Ta
    n_max = min(protocol.ticks, round(duration_s / period_s))
    options = RuntimeOptions(
        period_s=period_s, ring_capacity=max(n_max, 2), emg_ring_capacity=2, freeze_gc=False
    )
    runtime = assemble_runtime(
        devices,
        plan,
        device_limits=rig.stimulator.limits,
        clock=VirtualClock(),
        options=options,
    )
    start_devices(devices)
    truth = np.zeros((n_max, len(TRUTH_FIELDS)))
    identifications: list[SessionIdentification] = []
    failure: str | None = None
    n = 0
    for part in _parts(protocol):
        runtime.load_protocol(Protocol(part, period_s))
        runtime.arm(SIMULATION_CLINICIAN)
        first_row = n
        while n < n_max and runtime.run_until_done(1):
            hidden = rig.subject.truth()
            row = truth[n]
            for j, key in enumerate(("T", "Tcc", "lambda_1", "lambda_2", "fitness_1", "fitness_2")):
                row[j] = hidden[key]
            n += 1
            if progress is not None:
                progress(n)
        failure = runtime.protocol_failure
        if failure is not None or n >= n_max or part[-1].kind is not PipelinePhase.IDENTIFICATION:
            break
        found = _identify(runtime, first_row, n)
        if model.identifies:
            if found.result.parameters is None:
                identifications.append(found)
                failure = f"the identification gave no usable model: {found.result.quality.reason}"
                break
            pipeline = runtime.tick.pipeline
            identified = ParameterSet(
                found.result.parameters, pipeline.config.parameters.controller
            )
            runtime.reconfigure(replace(pipeline.config, parameters=identified))
            found = replace(found, applied=True)
        identifications.append(found)
    runtime.stop("the simulated session ended")
    rig.stimulator.close()
    ring = runtime.ring
    rows = ring.read(0).rows
    columns = {name: rows[:, ring.column(name)] for name in TICK_FIELDS + SUPERVISOR_FIELDS}
    columns.update({name: truth[:n, j] for j, name in enumerate(TRUTH_FIELDS)})
    code_to_phase = {code: phase.value for phase, code in PHASE_CODES.items()}
    pipeline = runtime.tick.pipeline
    return SessionResult(
        columns=columns,
        phases=[code_to_phase[code] for code in columns["phase"]],
        results=pipeline.results,
        failure=failure,
        subject=subject,
        pipeline_config=pipeline.config,
        model=model.name,
        identifications=tuple(identifications),
    )


def tracking_rms(result: SessionResult) -> float:
    """RMS of theta - theta_nom over the angle-control ticks (the paper's Fig. 7 measure)."""
    mask = np.asarray(result.phases) == PipelinePhase.ANGLE_CONTROL.value
    if not mask.any():
        return math.nan
    error = result.columns["theta"][mask] - result.columns["theta_nom"][mask]
    return float(np.sqrt(np.mean(error**2)))
