"""Closed-loop sessions on the virtual subject, with a virtual clock (as fast as possible).

The station as it runs with a person, with simulated devices: the subject's rig (a Stimulator,
EmgAmplifier and AngleSource) under the runtime the station itself assembles
(:func:`~server.runtime.assembly.assemble_runtime`: the stimulation guard, the safety
supervisor and its fault latch, the :class:`ControlPipeline`), playing a protocol on a virtual
clock. The default protocol is the
therapist's: λ-range calibration and λ-gain tuning of both muscles, then angle control of
steps and a slow sine within the subject's range, with a co-contraction change, then rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from control_core.parameters import AngleControllerParameters, ParameterSet, PlantParameters
from control_core.pipeline import (
    PHASE_CODES,
    PipelineConfig,
    PipelinePhase,
    PipelineResults,
)
from control_core.protocol import Protocol
from control_core.signals import SAMPLE_PERIOD_S
from devices.simulated import SubjectConfig, VirtualSubject
from devices.simulated.rig import SimulatedRig
from server.protocol_schemas import build_protocol
from server.runtime.assembly import RuntimePlan, assemble_runtime, start_devices
from server.runtime.clock import VirtualClock
from server.runtime.runtime import RuntimeOptions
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


def simulation_plan(
    subject: SubjectConfig,
    channels: tuple[int, int],
    supervisor_config: SupervisorConfig | None = None,
) -> RuntimePlan:
    """The runtime plan of a station on ``subject``: its identified model, the simulation's
    clinician limits on ``channels`` and ``supervisor_config`` (default:
    :meth:`SupervisorConfig.for_plant` of the model)."""
    parameters = identified_parameters(subject)
    return RuntimePlan(
        PipelineConfig(parameters=parameters),
        dict.fromkeys(channels, SIMULATION_CHANNEL_LIMITS),
        supervisor_config or SupervisorConfig.for_plant(parameters.plant),
    )


def identified_parameters(subject: SubjectConfig) -> ParameterSet:
    """The model the linearizer and angle controller use for ``subject`` (Table I form).

    What an identification (the paper's ref. [11]) would find for this subject at zero
    co-contraction: its mechanics and torque factors, the calcium pole a, and b_i = the λ-loop
    pole the tuning places. Fatigue, drift, friction and the co-contraction dependence stay
    unmodelled.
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


def default_protocol(plant: PlantParameters, duration_s: float) -> dict[str, Any]:
    """Calibrate and tune both muscles, rest 3 s, then angle control, then 2 s of rest.

    Angle control fills ``duration_s`` but for about 14 s of procedures and 5 s of rest:
    steps to ±A and a slow sine of amplitude A (A = 60 % of what the weaker direction holds at
    half recruitment, at most 0.1 rad), with the co-contraction raised from 0 to 0.1 halfway.
    """
    low, high = reachable_angles(plant, recruitment=0.5)
    amplitude = round(min(0.1, 0.6 * high, -0.6 * low), 3)
    control_s = max(duration_s - 19.0, 12.0)
    steps_s = control_s / 2.0
    step_s = steps_s / 6.0
    return {
        "phases": [
            {"kind": "lambda_range_calibration", "timeout_s": 30.0},
            {"kind": "lambda_gain_tuning", "timeout_s": 30.0},
            # The calibration ramps swing the arm: let it come back before controlling it.
            {"kind": "rest", "duration_s": 3.0},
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
class SessionResult:
    """Every tick of a simulated session, the procedures' results and how it ended."""

    columns: dict[str, np.ndarray]
    phases: list[str]
    results: PipelineResults
    failure: str | None
    subject: SubjectConfig
    pipeline_config: PipelineConfig


def session_protocol(
    subject: SubjectConfig, mapping: Mapping[str, Any] | None, duration_s: float
) -> Protocol:
    """The validated protocol for ``subject``: ``mapping``, or :func:`default_protocol`; its
    angles strictly inside the supervisor's safe range for the model, as on the server."""
    plant = identified_parameters(subject).plant
    if mapping is None:
        mapping = default_protocol(plant, duration_s)
    return build_protocol(
        mapping, plant.Ta, angle_range_rad=SupervisorConfig.for_plant(plant).angle_range_rad
    )


def run_session(
    subject: SubjectConfig,
    *,
    seed: int,
    eemg_mode: str = "raw",
    protocol: Protocol | None = None,
    duration_s: float = 90.0,
    progress: Callable[[int], None] | None = None,
) -> SessionResult:
    """Run ``protocol`` (default: :func:`default_protocol`) on a new virtual subject.

    The session ends when the protocol does, or after ``duration_s`` of simulated time.
    ``progress`` is called with the number of ticks done, every tick. A fault latches
    stimulation off as in the clinic and the session goes on unstimulated (columns
    ``armed`` and ``fault``).
    """
    protocol = protocol or session_protocol(subject, None, duration_s)
    rig = SimulatedRig(VirtualSubject(subject, seed, eemg_mode))
    devices = StationDevices(rig.stimulator, rig.emg, rig.angle)
    plan = simulation_plan(subject, devices.channels)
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
    runtime.load_protocol(protocol)
    runtime.arm(SIMULATION_CLINICIAN)
    truth = np.zeros((n_max, len(TRUTH_FIELDS)))
    n = 0
    while n < n_max and runtime.run_until_done(1):
        hidden = rig.subject.truth()
        row = truth[n]
        for j, key in enumerate(("T", "Tcc", "lambda_1", "lambda_2", "fitness_1", "fitness_2")):
            row[j] = hidden[key]
        n += 1
        if progress is not None:
            progress(n)
    failure = runtime.protocol_failure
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
    )


def tracking_rms(result: SessionResult) -> float:
    """RMS of theta - theta_nom over the angle-control ticks (the paper's Fig. 7 measure)."""
    mask = np.asarray(result.phases) == PipelinePhase.ANGLE_CONTROL.value
    if not mask.any():
        return math.nan
    error = result.columns["theta"][mask] - result.columns["theta_nom"][mask]
    return float(np.sqrt(np.mean(error**2)))
