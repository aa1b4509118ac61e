"""Closed-loop sessions on the virtual subject: calibration, tuning, then angle control."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from control_core.pipeline import PipelinePhase
from devices.simulated import SubjectConfig, list_presets, load_subject_config
from server.simulation import run_session, tracking_rms, true_parameters

TRACKING_RMS_BOUND_RAD = 0.02
"""The issue allows 0.05 rad; the shipped presets reach 0.003-0.007 rad, so 0.02 rad still
catches a controller that is off by a factor of three (e.g. a wrong gain or model)."""


def _with_fatigue(subject: SubjectConfig) -> SubjectConfig:
    """Every preset with fatigue on: T_fat 40 s where the preset has none (T_rec 60 s)."""
    muscles = {}
    for name in ("muscle1", "muscle2"):
        muscle = getattr(subject, name)
        if math.isinf(muscle.fatigue.fatigue_time_s):
            fatigue = dataclasses.replace(muscle.fatigue, fatigue_time_s=40.0, recovery_time_s=60.0)
            muscle = dataclasses.replace(muscle, fatigue=fatigue)
        muscles[name] = muscle
    return dataclasses.replace(subject, **muscles)


@pytest.mark.parametrize("eemg_mode", ["feature", "raw"])
@pytest.mark.parametrize("preset", [name for name, _ in list_presets()])
def test_session_tracks_theta_nom_on_every_preset(preset: str, eemg_mode: str) -> None:
    subject = _with_fatigue(load_subject_config(preset))
    result = run_session(subject, seed=3, eemg_mode=eemg_mode, duration_s=90.0)
    assert result.failure is None
    phases = np.asarray(result.phases)
    assert (phases == PipelinePhase.ANGLE_CONTROL.value).sum() * 0.036 > 60.0
    rms = tracking_rms(result)
    assert rms <= TRACKING_RMS_BOUND_RAD, f"{preset}/{eemg_mode}: RMS {rms:.4f} rad"
    # Fatigue was at work: some fitness was lost during the session.
    fitness = min(result.columns["fitness1"].min(), result.columns["fitness2"].min())
    assert fitness < 0.97
    for muscle in (1, 2):
        assert result.results.muscle(muscle).gain is not None


def test_calibration_recovers_the_subjects_curve() -> None:
    """Threshold and saturation within 0.02 v of the truth (charge map: 10 000 nC per unit v)."""
    subject = load_subject_config("nominal")
    result = run_session(subject, seed=5, eemg_mode="raw", duration_s=30.0)
    for muscle, truth in ((1, subject.muscle1), (2, subject.muscle2)):
        curve = result.results.muscle(muscle).lambda_range.curve
        assert curve.threshold == pytest.approx(truth.recruitment.threshold_nC / 10_000, abs=0.02)
        assert curve.saturation == pytest.approx(truth.recruitment.saturation_nC / 10_000, abs=0.02)


def test_the_linearizer_model_is_the_subjects_identification() -> None:
    subject = load_subject_config("weak_posterior")
    plant = true_parameters(subject).plant
    assert plant.ks2_J == 0.3
    assert plant.Km_J == subject.mechanics.Km_J_s2
    assert plant.b1 == plant.b2 == 0.65


def test_a_session_is_deterministic_for_a_seed() -> None:
    subject = load_subject_config("noisy_emg")
    first = run_session(subject, seed=11, eemg_mode="raw", duration_s=25.0)
    again = run_session(subject, seed=11, eemg_mode="raw", duration_s=25.0)
    other = run_session(subject, seed=12, eemg_mode="raw", duration_s=25.0)
    np.testing.assert_array_equal(first.columns["theta"], again.columns["theta"])
    assert np.max(np.abs(first.columns["theta"] - other.columns["theta"])) > 1e-6


def test_stimulation_goes_through_the_guard() -> None:
    result = run_session(
        load_subject_config("nominal"), seed=2, eemg_mode="feature", duration_s=30.0
    )
    columns = result.columns
    charge = columns["stim_current_mA1"] * columns["stim_pulse_width_us1"]
    assert charge.max() <= 10_000.0
    assert np.all(np.diff(columns["stim_current_mA1"]) <= 5.0 + 1e-9)
    # The guard never sends more than the pipeline asked for.
    assert np.all(columns["stim_pulse_width_us1"] <= columns["pulse_width_us1"] + 1e-9)
