"""control_core.emg: frame validity, blanking and high-pass, normalisation, the PEF."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_core.emg import (
    EmgCalibration,
    EmgEstimator,
    EmgParams,
    FrameStatus,
    frame_operator,
)
from control_core.errors import ParameterError
from control_core.signals import EMG_FRAME_SAMPLES, EMG_SAMPLE_RATE_HZ

T_MS = 1000.0 * np.arange(EMG_FRAME_SAMPLES) / EMG_SAMPLE_RATE_HZ
WAVE = ((T_MS - 7.0) / 2.0) * np.exp(-(((T_MS - 7.0) / 2.0) ** 2))
WAVE /= np.max(np.abs(WAVE))
"""A biphasic M-wave, peak 1, centred 7 ms after the stimulus."""

CALIBRATION = EmgCalibration(lambda_base_V=0.0, lambda_max_V=1.0)


def frame(amplitude_V: float, rng: np.random.Generator, noise_V: float = 5e-6) -> np.ndarray:
    out = amplitude_V * WAVE + noise_V * rng.standard_normal(EMG_FRAME_SAMPLES)
    out[:3] += 0.05 * np.exp(-np.arange(3) / 1.2)  # a stimulation artefact in the blanking
    return out


def feature_of(amplitude_V: float, params: EmgParams | None = None, seed: int = 0) -> float:
    estimator = EmgEstimator(params or EmgParams(), CALIBRATION)
    return estimator.step(frame(amplitude_V, np.random.default_rng(seed), noise_V=0.0)).feature


# -- parameters -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"blanking_ms": 0.0}, "blanking_ms"),
        ({"window_start_ms": 2.0}, "window_start_ms"),
        ({"window_end_ms": 40.0}, "window_end_ms"),
        ({"window_start_ms": 10.0, "window_end_ms": 10.1}, "window_end_ms"),
        ({"highpass_cutoff_Hz": 3000.0}, "highpass_cutoff_Hz"),
        ({"highpass_order": 0}, "highpass_order"),
        ({"pef_order": 9}, "pef_order"),
        ({"pef_step": 2.0}, "pef_step"),
        ({"pef_enabled": 1}, "pef_enabled"),
        ({"saturation_fraction": 1.5}, "saturation_fraction"),
        ({"flat_ptp_V": math.nan}, "flat_ptp_V"),
    ],
)
def test_params_are_validated(kwargs: dict, field: str) -> None:
    with pytest.raises(ParameterError) as info:
        EmgParams(**kwargs)
    assert info.value.field == field


def test_calibration_is_validated() -> None:
    with pytest.raises(ParameterError) as info:
        EmgCalibration(1e-3, 1e-3)
    assert info.value.field == "lambda_max_V"
    with pytest.raises(ParameterError) as info:
        EmgCalibration(-1e-6, 1e-3)
    assert info.value.field == "lambda_base_V"


def test_default_windows_in_samples() -> None:
    params = EmgParams()
    assert params.blanking_samples == 12
    assert params.window_samples == (16, 72)
    assert frame_operator(params).shape == (56, EMG_FRAME_SAMPLES)


# -- validity ---------------------------------------------------------------------------------


def test_invalid_frames_are_flagged_with_their_reason() -> None:
    estimator = EmgEstimator(EmgParams(), CALIBRATION)
    rng = np.random.default_rng(1)
    good = frame(1e-3, rng)
    nan_frame = good.copy()
    nan_frame[50] = math.nan
    clipped = good.copy()
    clipped[40] = 0.1
    dead = np.zeros(EMG_FRAME_SAMPLES)
    dead[:5] = 0.05  # an artefact on a dead channel is not a signal
    cases = [
        (None, FrameStatus.MISSING),
        (good[:-1], FrameStatus.WRONG_LENGTH),
        (good.reshape(12, 12), FrameStatus.WRONG_LENGTH),
        ([0.0] * EMG_FRAME_SAMPLES, FrameStatus.WRONG_LENGTH),
        (nan_frame, FrameStatus.NON_FINITE),
        (clipped, FrameStatus.SATURATED),
        (dead, FrameStatus.FLAT),
        (np.full(EMG_FRAME_SAMPLES, 3e-3), FrameStatus.FLAT),
    ]
    for bad, reason in cases:
        estimate = estimator.step(bad)  # type: ignore[arg-type]
        assert not estimate.valid
        assert estimate.reason is reason
        assert math.isnan(estimate.lambda_hat)
        assert math.isnan(estimate.feature)
    estimate = estimator.step(good)
    assert estimate.valid
    assert estimate.reason is FrameStatus.OK


def test_saturated_artefact_inside_the_blanking_is_fine() -> None:
    params = EmgParams()
    rng = np.random.default_rng(2)
    f = frame(1e-3, rng)
    f[:4] = params.input_range_V
    assert EmgEstimator(params, CALIBRATION).step(f).valid


# -- blanking, high-pass, feature, normalisation ----------------------------------------------


def test_feature_is_linear_in_the_m_wave_and_ignores_the_artefact() -> None:
    one = feature_of(1e-3)
    assert one > 0.0
    assert feature_of(2e-3) == pytest.approx(2.0 * one, rel=1e-9)
    estimator = EmgEstimator(EmgParams(), CALIBRATION)
    artefact_only = np.zeros(EMG_FRAME_SAMPLES)
    artefact_only[:12] = 0.05 * np.exp(-np.arange(12) / 1.2)
    artefact_only[12:] = 1e-5 * np.sin(np.arange(EMG_FRAME_SAMPLES - 12))  # keep it alive
    assert estimator.step(artefact_only).feature < 0.02 * one


def test_dc_offset_does_not_change_the_feature() -> None:
    rng = np.random.default_rng(3)
    f = frame(1e-3, rng)
    estimator = EmgEstimator(EmgParams(), CALIBRATION)
    plain = estimator.step(f).feature
    shifted = estimator.step(f + 0.02).feature
    assert shifted == pytest.approx(plain, rel=1e-9)


def test_high_pass_removes_slow_drift() -> None:
    slow = 2e-3 * np.sin(2.0 * math.pi * 2.0 * T_MS / 1000.0)  # 2 Hz motion artefact
    estimator = EmgEstimator(EmgParams(), CALIBRATION)
    base = feature_of(1e-3)
    drifted = estimator.step(1e-3 * WAVE + slow).feature
    assert drifted == pytest.approx(base, rel=0.1)
    unfiltered = float(np.mean(np.abs((1e-3 * WAVE + slow - slow[12])[16:72])))
    assert abs(unfiltered - base) > 5 * abs(drifted - base)


def test_normalisation_maps_the_calibrated_range_and_clips() -> None:
    full = feature_of(1e-3)
    calibration = EmgCalibration(0.0, full)  # noise-free frames: no wave, no feature
    estimator = EmgEstimator(EmgParams(), calibration)
    rng = np.random.default_rng(4)
    assert estimator.step(frame(0.5e-3, rng, noise_V=0.0)).lambda_hat == pytest.approx(
        0.5, abs=1e-6
    )
    assert estimator.step(frame(2e-3, rng, noise_V=0.0)).lambda_hat == 1.0
    estimator.set_calibration(EmgCalibration(2.0 * full, 4.0 * full))
    assert estimator.step(frame(1e-3, rng, noise_V=0.0)).lambda_hat == 0.0


def test_the_noise_floor_comes_off_in_quadrature_so_partial_recruitment_reads_true() -> None:
    """Noise a tenth of the wave's peak: calibrated on its floor and at full recruitment, λ̂
    reads 0.1, 0.2 and 0.5 of the wave within 0.03; the floor taken off linearly would read
    0.03, 0.11 and 0.42 (the noise adds in power, not in amplitude)."""
    rng = np.random.default_rng(7)
    noise_V = 1e-4

    def features(amplitude_V: float) -> np.ndarray:
        estimator = EmgEstimator(EmgParams(), CALIBRATION)
        frames = [frame(amplitude_V, rng, noise_V=noise_V) for _ in range(400)]
        return np.array([estimator.step(f).feature for f in frames])

    floor, full = float(np.mean(features(0.0))), float(np.mean(features(1e-3)))
    estimator = EmgEstimator(EmgParams(), EmgCalibration(floor, full))
    for fraction in (0.1, 0.2, 0.5):
        frames = [frame(fraction * 1e-3, rng, noise_V=noise_V) for _ in range(400)]
        read = np.mean([estimator.step(f).lambda_hat for f in frames])
        assert read == pytest.approx(fraction, abs=0.03)
        linear = (np.mean(features(fraction * 1e-3)) - floor) / (full - floor)
        assert linear < fraction - 0.06


# -- prediction-error filter -------------------------------------------------------------------


def test_pef_recovers_the_m_wave_and_rejects_non_repeating_emg() -> None:
    rng = np.random.default_rng(5)
    clean_feature = feature_of(1e-3)
    params_on, params_off = EmgParams(pef_enabled=True), EmgParams()
    with_pef, without = EmgEstimator(params_on, CALIBRATION), EmgEstimator(params_off, CALIBRATION)
    on, off = [], []
    for _ in range(300):
        f = frame(1e-3, rng, noise_V=1.5e-4)  # strong, non-repeating "volitional" noise
        on.append(with_pef.step(f).feature)
        off.append(without.step(f).feature)
    err_on = abs(np.mean(on[100:]) - clean_feature)
    err_off = abs(np.mean(off[100:]) - clean_feature)
    assert err_on < 0.5 * err_off
    assert err_on < 0.1 * clean_feature


def test_pef_bypasses_until_it_has_history_and_invalid_frames_leave_no_trace() -> None:
    rng = np.random.default_rng(6)
    frames = [frame(1e-3, rng) for _ in range(40)]
    a = EmgEstimator(EmgParams(pef_enabled=True), CALIBRATION)
    b = EmgEstimator(EmgParams(pef_enabled=True), CALIBRATION)
    plain = EmgEstimator(EmgParams(), CALIBRATION)
    for k, f in enumerate(frames):
        if k % 5 == 0:
            assert not b.step(None).valid
            assert not b.step(np.zeros(EMG_FRAME_SAMPLES)).valid
        fa, fb = a.step(f).feature, b.step(f).feature
        assert fa == fb
        if k < a.params.pef_order:
            assert fa == plain.step(f).feature
    a.reset()
    assert a.step(frames[0]).feature == plain.step(frames[0]).feature


def test_pef_survives_a_jump_from_no_wave_to_full() -> None:
    rng = np.random.default_rng(7)
    estimator = EmgEstimator(EmgParams(pef_enabled=True), CALIBRATION)
    for _ in range(60):
        estimator.step(frame(0.0, rng))
    full = feature_of(2e-3)
    after = [estimator.step(frame(2e-3, rng)).feature for _ in range(60)]
    assert max(after) < 1.2 * full  # no overshoot from weights thrown off
    assert after[-1] == pytest.approx(full, rel=0.05)
