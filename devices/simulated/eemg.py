"""Synthetic stimulus-locked eEMG frames at 4 kHz (docs/devices.md).

Per channel and pulse, with t = n / f_s the time since the stimulus (sample 0 = onset):

    s(t) = A_art · I · exp(−t / τ_art)                       stimulation artefact
         + M_peak · g_EMG · λ · m(t − L)                     M-wave, m = Hermite–Rodriguez 1st order
         + e_vol(t) · v(t)                                   volitional EMG, 20–450 Hz, in bursts
         + σ_n · w(t) + A_mains · sin(2π 50 Hz (t0 + t))     amplifier noise and mains
    frame = clip(s, −range, +range)

m(τ) = (τ/w)·exp(−τ²/w²), normalised to a peak of 1, is biphasic and lasts about ±3 w (notes
§2.3). The volitional carrier v is read from a bank of band-limited noise made once from the
seed; its envelope e_vol is a burst process (Poisson onsets, exponential durations) smoothed
over ``VOLITIONAL_ENVELOPE_TIME_S``, so it is not locked to the stimulus. Everything that does
not change from pulse to pulse is precomputed; one tick is a batched (2 × 6)·(6 × 144) product.
"""

from __future__ import annotations

import math

import numpy as np

from control_core.signals import EMG_FRAME_SAMPLES, EMG_SAMPLE_RATE_HZ, SAMPLE_PERIOD_S
from devices.simulated.config import EmgChannelConfig

MAINS_FREQUENCY_HZ = 50.0
"""Mains pick-up frequency (the set-up of the paper is in Berlin)."""

VOLITIONAL_BAND_HZ = (20.0, 450.0)
"""Surface-EMG band of the volitional carrier."""

VOLITIONAL_FILTER_ORDER = 4
"""Butterworth band-pass order for the carrier: sharp enough, and cheap at set-up time."""

VOLITIONAL_BANK_FRAMES = 512
"""Carrier bank length in frames (18.4 s per channel); it is replayed cyclically. Its period is
far longer than any stimulus-locked filter's memory (a few frames), so replay is never locked."""

VOLITIONAL_ENVELOPE_TIME_S = 0.1
"""Rise/decay time of a volitional burst's envelope: a voluntary contraction ramps over
about 0.1 s rather than switching within one pulse [assumption]."""

_BANK_WARMUP_SAMPLES = 4000
"""Samples discarded from the band-pass output so that the bank starts in steady state (1 s)."""

_N_BASIS = 6
"""Rows of the per-channel basis: artefact, M-wave, volitional, white noise, mains sin, cos."""


def m_wave_template(latency_ms: float, width_ms: float) -> np.ndarray:
    """Hermite–Rodriguez first-order wave over one frame, peak |m| = 1."""
    t_ms = 1000.0 * np.arange(EMG_FRAME_SAMPLES) / EMG_SAMPLE_RATE_HZ
    u = (t_ms - latency_ms) / width_ms
    wave = u * np.exp(-(u**2))
    return wave / np.max(np.abs(wave))


def artefact_template(tau_ms: float) -> np.ndarray:
    """exp(−t/τ) over one frame, 1 at the stimulus onset."""
    t_ms = 1000.0 * np.arange(EMG_FRAME_SAMPLES) / EMG_SAMPLE_RATE_HZ
    return np.exp(-t_ms / tau_ms)


class EemgSynthesizer:
    """Frames for both channels, one pulse at a time; draws from the subject's generator."""

    __slots__ = (
        "_active_s",
        "_alpha",
        "_bank",
        "_basis",
        "_burst_duration_s",
        "_burst_probability",
        "_channels",
        "_envelope",
        "_mains_omega",
        "_position",
        "_range",
        "_rng",
        "_uniforms",
        "_white",
    )

    def __init__(
        self, channels: tuple[EmgChannelConfig, EmgChannelConfig], rng: np.random.Generator
    ) -> None:
        from scipy.signal import butter, sosfilt  # noqa: PLC0415 - scipy only when a subject is built

        n = EMG_FRAME_SAMPLES
        self._channels = channels
        self._rng = rng
        sos = butter(
            VOLITIONAL_FILTER_ORDER,
            VOLITIONAL_BAND_HZ,
            btype="bandpass",
            fs=EMG_SAMPLE_RATE_HZ,
            output="sos",
        )
        length = VOLITIONAL_BANK_FRAMES * n
        carrier = sosfilt(sos, rng.standard_normal((2, length + _BANK_WARMUP_SAMPLES)), axis=1)
        carrier = carrier[:, _BANK_WARMUP_SAMPLES:]
        self._bank = carrier / np.std(carrier, axis=1, keepdims=True)
        self._position = 0
        t_s = np.arange(n) / EMG_SAMPLE_RATE_HZ
        self._mains_omega = 2.0 * math.pi * MAINS_FREQUENCY_HZ
        self._basis = np.zeros((2, _N_BASIS, n))
        for c, cfg in enumerate(channels):
            self._basis[c, 0] = artefact_template(cfg.artefact_tau_ms)
            self._basis[c, 1] = m_wave_template(cfg.m_wave_latency_ms, cfg.m_wave_width_ms)
            self._basis[c, 4] = np.sin(self._mains_omega * t_s)
            self._basis[c, 5] = np.cos(self._mains_omega * t_s)
        self._range = np.array([cfg.adc_range_V for cfg in channels]).reshape(2, 1, 1)
        self._white = np.empty((2, n))
        self._uniforms = np.empty(4)
        self._burst_probability = [
            min(1.0, cfg.volitional_burst_rate_hz * SAMPLE_PERIOD_S) for cfg in channels
        ]
        self._burst_duration_s = [cfg.volitional_burst_duration_s for cfg in channels]
        self._active_s = [0.0, 0.0]
        self._envelope = [0.0, 0.0]
        self._alpha = 1.0 - math.exp(-SAMPLE_PERIOD_S / VOLITIONAL_ENVELOPE_TIME_S)

    def _volitional_envelopes(self) -> tuple[float, float]:
        """Advance the burst processes by one tick; the envelopes' RMS levels in volts."""
        self._rng.random(out=self._uniforms)
        u = self._uniforms.tolist()
        out = []
        for c in (0, 1):
            if self._active_s[c] > 0.0:
                self._active_s[c] -= SAMPLE_PERIOD_S
            elif u[2 * c] < self._burst_probability[c]:
                # Exponential burst duration with the configured mean.
                self._active_s[c] = -self._burst_duration_s[c] * math.log1p(-u[2 * c + 1])
            target = self._channels[c].volitional_rms_V if self._active_s[c] > 0.0 else 0.0
            self._envelope[c] += self._alpha * (target - self._envelope[c])
            out.append(self._envelope[c])
        return out[0], out[1]

    def frames(
        self,
        lam: tuple[float, float],
        current_mA: tuple[float, float],
        emg_gain: tuple[float, float],
        t0_s: float,
    ) -> np.ndarray:
        """The two channels' frames (a new (2, 144) array, volts) for one pulse at ``t0_s``.

        ``current_mA`` is the current that actually flowed (0 with the electrode off);
        ``lam`` the true recruitment of this pulse.
        """
        n = EMG_FRAME_SAMPLES
        env1, env2 = self._volitional_envelopes()
        self._rng.standard_normal(out=self._white)
        basis = self._basis
        basis[:, 3] = self._white
        start = self._position
        basis[:, 2] = self._bank[:, start : start + n]
        self._position = (start + n) % self._bank.shape[1]
        phase = self._mains_omega * t0_s
        cos_phase, sin_phase = math.cos(phase), math.sin(phase)
        c1, c2 = self._channels
        coef = np.array(
            [
                [
                    [
                        c1.artefact_V_per_mA * current_mA[0],
                        c1.m_wave_peak_V * emg_gain[0] * lam[0],
                        env1,
                        c1.noise_rms_V,
                        c1.mains_V * cos_phase,
                        c1.mains_V * sin_phase,
                    ]
                ],
                [
                    [
                        c2.artefact_V_per_mA * current_mA[1],
                        c2.m_wave_peak_V * emg_gain[1] * lam[1],
                        env2,
                        c2.noise_rms_V,
                        c2.mains_V * cos_phase,
                        c2.mains_V * sin_phase,
                    ]
                ],
            ]
        )
        out = np.matmul(coef, basis)
        np.clip(out, -self._range, self._range, out=out)
        return out[:, 0, :]
