"""No oracle: the default simulated session calibrates, tunes, identifies the subject's model
in its identification phase (a PRBS on r_λ) and controls the angle with it.

The truth an estimate is compared with is the subject's at the start of the record (a muscle
that fatigues is judged against its rested torque), in the units the station measures: the
torque factors ks_i·θmax_i/J per unit of λ̂ (raw eEMG: λ̂ is normalised to the most the
calibration could recruit, lambda_max of the subject's recruitment; feature-level λ̂ is the
subject's λ itself), and b_i the first-order fit of the subject's noise-free λ, taken when λ̂
is (one tick after the pulse), on r_λi. Tolerances: Km/J and Rm/J 20 %, ks_i·θmax_i/J 15 %, a
and b_i 0.1, angle control 0.02 rad RMS, on every shipped preset with raw and feature-level
eEMG and on subject files with fatigue off and on.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from control_core.gain_tuning import identify_first_order_loop
from control_core.pipeline import PipelinePhase
from devices.simulated import SubjectConfig, list_presets
from server.simulation import (
    SessionResult,
    default_protocol,
    model_choice,
    run_session,
    session_protocol,
    tracking_rms,
    true_parameters,
)
from server.study_inputs import load_subject

DURATION_S = 110.0
"""Procedures (about 14 s), the 60 s identification, rests and about 28 s of angle control."""
TRACKING_RMS_BOUND_RAD = 0.02
EEMG_MODES = ("raw", "feature")
PERTURBED = """
description = "Table I(b) with every gain moved by 25 %"
[mechanics]
Km_J_s2 = 5.525
Rm_J_s = 2.115
[muscle1]
ks_J_s2 = 1.485
[muscle2]
ks_J_s2 = 0.635
"""
MILD_FATIGUE = """
[muscle1.fatigue]
fatigue_time_s = 300.0
[muscle2.fatigue]
fatigue_time_s = 300.0
"""


@dataclass(frozen=True, slots=True)
class Run:
    eemg_mode: str
    result: SessionResult


def _run(subject: SubjectConfig, eemg_mode: str, model: str = "identified") -> Run:
    choice = model_choice(subject, model)
    protocol = session_protocol(subject, None, DURATION_S, model=choice.initial(), identify=True)
    result = run_session(
        subject, seed=3, eemg_mode=eemg_mode, protocol=protocol, duration_s=DURATION_S, model=choice
    )
    return Run(eemg_mode, result)


def _subject_file(tmp_path: Path, text: str) -> SubjectConfig:
    path = tmp_path / "subject.toml"
    path.write_text(text, encoding="utf-8")
    return load_subject(str(path))


def _errors(done: Run) -> dict[str, float]:
    """Relative errors of Km/J, Rm/J, the torque factors; absolute ones of a and b_i."""
    run = done.result
    (found,) = run.identifications
    estimates = found.result.estimates
    truth = true_parameters(run.subject).plant
    rows = slice(found.rows.first_row, found.rows.first_row + found.rows.record.n_samples)
    errors = {
        "Km_J": estimates["Km_J"] / truth.Km_J - 1.0,
        "Rm_J": estimates["Rm_J"] / truth.Rm_J - 1.0,
        "a": estimates["a"] - truth.a,
    }
    for i, muscle in ((1, run.subject.muscle1), (2, run.subject.muscle2)):
        scale = muscle.recruitment.lambda_max if done.eemg_mode == "raw" else 1.0
        torque = getattr(truth, f"ks{i}_J") * getattr(truth, f"theta_max{i}") * scale
        errors[f"torque{i}"] = estimates[f"ks{i}_J"] * estimates[f"theta_max{i}"] / torque - 1.0
        lam = run.columns[f"true_lambda{i}"][rows] / scale
        seen = np.concatenate((lam[:1], lam[:-1]))  # λ̂(k) is evoked by the pulse of k − 1
        loop = identify_first_order_loop(run.columns[f"r_lambda{i}"][rows], seen)
        errors[f"b{i}"] = estimates[f"b{i}"] - loop.b
    return errors


TOLERANCES = {
    "Km_J": 0.2, "Rm_J": 0.2, "torque1": 0.15, "torque2": 0.15, "a": 0.1, "b1": 0.1, "b2": 0.1,
}  # fmt: skip


def _assert_within_tolerances(run: Run, what: str, names: tuple[str, ...]) -> None:
    errors = _errors(run)
    message = f"{what}: " + ", ".join(f"{k} {v:+.3f}" for k, v in errors.items())
    for name in names:
        assert abs(errors[name]) <= TOLERANCES[name], message


def _assert_controlled_with_it(done: Run, what: str) -> None:
    run = done.result
    assert run.failure is None, what
    (found,) = run.identifications
    assert found.applied
    assert run.pipeline_config.parameters.plant == found.result.parameters
    phases = np.asarray(run.phases)
    assert (phases == PipelinePhase.ANGLE_CONTROL.value).sum() * 0.036 > 20.0
    rms = tracking_rms(run)
    assert rms <= TRACKING_RMS_BOUND_RAD, f"{what}: RMS {rms:.4f} rad"


@functools.cache
def _preset_run(preset: str, eemg_mode: str) -> Run:
    return _run(load_subject(preset), eemg_mode)


@pytest.mark.parametrize("eemg_mode", EEMG_MODES)
@pytest.mark.parametrize("preset", [name for name, _ in list_presets()])
def test_every_preset_is_identified_and_controlled_with_its_model(
    preset: str, eemg_mode: str
) -> None:
    run = _preset_run(preset, eemg_mode)
    what = f"{preset}, {eemg_mode}"
    _assert_controlled_with_it(run, what)
    _assert_within_tolerances(run, what, tuple(TOLERANCES))


def test_the_effects_beyond_table_1_are_estimated_and_reported() -> None:
    """The nominal subject's Coulomb friction (0.05 rad/s²) and co-contraction stiffness and
    damping (2 1/rad, 0.5 s/rad); the tilted plane's constant torque (0.25 sin 0.3 = 0.074
    rad/s² at θ = 0) and the sticky joint's friction (0.2); the fatigue of strong_fatigue."""
    nominal = _preset_run("nominal", "raw").result.identifications[0].result.unmodelled
    assert nominal["coulomb_friction"] == pytest.approx(0.05, rel=0.2)
    assert nominal["co_contraction_stiffness"] == pytest.approx(2.0, rel=0.2)
    assert nominal["co_contraction_damping"] == pytest.approx(0.5, rel=0.3)
    assert abs(nominal["torque_offset"]) < 0.02
    assert abs(nominal["fatigue1"]) < 0.01
    sticky = _preset_run("sticky_tilted", "raw").result.identifications[0].result.unmodelled
    assert sticky["torque_offset"] == pytest.approx(0.074, rel=0.2)
    assert sticky["coulomb_friction"] == pytest.approx(0.2, rel=0.15)
    tired = _preset_run("strong_fatigue", "raw").result.identifications[0].result.unmodelled
    assert tired["fatigue1"] > 0.015
    assert tired["fatigue2"] > 0.015
    document = _preset_run("nominal", "raw").result.identifications[0].result.to_dict()
    assert document["unmodelled"] == pytest.approx(nominal)


@pytest.mark.parametrize("eemg_mode", EEMG_MODES)
@pytest.mark.parametrize("fatigue", [False, True])
def test_a_subject_file_is_identified(fatigue: bool, eemg_mode: str, tmp_path: Path) -> None:
    subject = _subject_file(tmp_path, PERTURBED + (MILD_FATIGUE if fatigue else ""))
    run = _run(subject, eemg_mode)
    what = f"perturbed, fatigue {fatigue}, {eemg_mode}"
    if fatigue:
        assert run.result.columns["fitness1"].min() < 0.97  # fatigue was at work
    _assert_within_tolerances(run, what, tuple(TOLERANCES))
    _assert_controlled_with_it(run, what)


def test_the_identification_phase_drives_the_lambda_loops_without_the_linearizer() -> None:
    run = _run(load_subject("nominal"), "feature", model="truth").result
    phases = np.asarray(run.phases)
    rows = phases == PipelinePhase.IDENTIFICATION.value
    assert rows.sum() == pytest.approx(60.0 / 0.036, abs=10)
    assert set(run.columns["linearizer_case"][rows].tolist()) == {-1.0}
    for i in (1, 2):
        r = run.columns[f"r_lambda{i}"][rows]
        assert {round(v, 6) for v in r[200:].tolist()} <= {0.0, 0.05, 0.1, 0.9}
    # The truth model controls throughout, the identification is written but not applied.
    (found,) = run.identifications
    assert not found.applied
    assert run.pipeline_config.parameters == true_parameters(run.subject)


WEAKER = """
description = "Table I(b) with its arm 25 % stiffer and more damped, its muscles 25 % weaker"
[mechanics]
Km_J_s2 = 5.525
Rm_J_s = 3.525
[muscle1]
ks_J_s2 = 0.891
[muscle2]
ks_J_s2 = 0.635
"""
FAST_STEPS = [0.0, 0.08, -0.06, 0.1, -0.1, 0.04, -0.08, 0.1, 0.0, -0.1]
FAST_STEPS += [0.06, -0.04, 0.09, -0.09, 0.0, 0.07, -0.07, 0.1, -0.05, 0.0]


def _fast_steps_rms(subject: SubjectConfig, model: str) -> float:
    """Angle control of steps every 1.5 s at Tcc_d 0.1 after the default identification."""
    choice = model_choice(subject, model)
    mapping = default_protocol(choice.initial().plant, DURATION_S, identify=True)
    reference = {"shape": "steps", "levels_rad": FAST_STEPS, "step_duration_s": 1.5}
    control = {"kind": "angle_control", "duration_s": 30.0, "reference": reference, "Tcc_d": 0.1}
    mapping["phases"][-2] = control
    protocol = session_protocol(subject, mapping, 200.0, model=choice.initial())
    run = run_session(
        subject, seed=3, eemg_mode="raw", protocol=protocol, duration_s=200.0, model=choice
    )
    assert run.failure is None
    return tracking_rms(run)


def test_a_subject_off_table_1b_is_controlled_better_with_its_identified_model(
    tmp_path: Path,
) -> None:
    subject = _subject_file(tmp_path, WEAKER)
    identified = _fast_steps_rms(subject, "identified")
    table = _fast_steps_rms(subject, "table-1b")
    # Measured: 0.0152 rad against 0.0222 rad (32 % less; the subject's truth: 0.0156 rad).
    assert identified < 0.8 * table, f"identified {identified:.4f} rad, Table I(b) {table:.4f} rad"
