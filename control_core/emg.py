"""From one stimulus-locked eEMG frame to the recruitment estimate λ̂ (docs/control-core.md).

The pipeline of docs/control-core.md (eEMG → λ̂), per
frame s_k[n], n = 0 … 143 (4 kHz × 36 ms, sample 0 = stimulus onset):

1. **Validity.** A missing frame, a frame of the wrong length, non-finite samples, a saturated
   amplifier or a flat (dead) channel after the blanking interval give ``valid = False`` and
   λ̂ = NaN; the λ-controller then holds its intensity.
2. **Blank** the stimulation artefact: samples n < n_b are zeroed and the rest is referenced to
   s_k[n_b], so the filter below starts at rest and neither a DC offset nor the artefact's tail
   becomes a step at the blanking edge.
3. **High-pass** (Butterworth, zero initial state per frame) against motion artefact and DC.
   Steps 2–3 are linear and the frame has a fixed length, so together they are one precomputed
   matrix, applied to the feature window's rows only.
4. **Optional stimulus-locked prediction-error filter** across frames (normalised LMS):
   per post-stimulus sample n, ŝ_k[n] = w[n]ᵀ x_k[n], x_k[n] = [s_{k−1}[n], …,
   s_{k−M}[n]], predicts the M-wave, which repeats from pulse to pulse; the prediction error
   ε_k = s_k − ŝ_k is the volitional EMG, which does not. λ̂ then comes from ŝ_k. The update
   w[n] += μ clip(ε_k[n], ±‖x_k[n]‖) x_k[n] / (‖x_k[n]‖² + δ) is NLMS with the error clipped
   at the regressor's norm, so that no weight moves by more than μ per frame and a jump of the
   wave cannot throw the weights off (our robustness change). Where
   the wave is small against volitional EMG the weights shrink towards zero, which is what
   suppresses the volitional EMG; the price is lag: a ramp is tracked within a frame or two,
   but after a step from no recruitment to full recruitment the estimate needs about 30 frames
   (1 s) to come within 5 % at the default μ (measured on the simulated subject). Bypass the
   filter when there is no volitional activity.
5. **Feature**: mean rectified value over the post-stimulus window W, in volts
   (the rectified integral of Klauer et al.).
6. **Normalise** to the calibrated range (the λ-range calibration, docs/control-core.md),
   taking the noise floor off in quadrature (:func:`wave_feature`):
   λ̂ = clip(√(feature² − λ_base²) / √(λ_max² − λ_base²), 0, 1). Noise and volitional EMG
   are independent of the M-wave, so they add to it in power, not in amplitude: a linear
   (feature − λ_base) under-reads partial recruitment, where the wave is not far above the
   floor (on a subject with volitional bursts 0.6 of the truth at λ ≈ 0.16), while it is
   exact at λ_max and at the floor.

The window timings and filter orders are typical surface-EMG values, not the authors';
every one is a parameter. Pure: no I/O, no clocks; the only state is the
predictor's history and weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from control_core.errors import ParameterError
from control_core.signals import EMG_FRAME_SAMPLES, EMG_SAMPLE_RATE_HZ
from control_core.validation import finite, integer_within, positive, within

DEFAULT_INPUT_RANGE_V = 0.1
"""Amplifier input range ±100 mV assumed for the PhysioSense 24-bit amplifier [assumption:
the paper gives only its resolution and rate, Sec. II-A]."""

MAX_PEF_ORDER = 8
"""Frames of memory of the prediction-error filter (M of step 4: 2–3)."""


class FrameStatus(StrEnum):
    """Why a frame was (in)valid."""

    OK = "ok"
    MISSING = "missing"
    """No frame (dropped, or the amplifier reports the channel dead)."""
    WRONG_LENGTH = "wrong_length"
    NON_FINITE = "non_finite"
    SATURATED = "saturated"
    """The amplifier clipped after the blanking interval."""
    FLAT = "flat"
    """Peak-to-peak after blanking below the flat limit: a dead or disconnected channel."""


@dataclass(frozen=True, slots=True)
class EmgParams:
    """Processing parameters of the eEMG → λ̂ pipeline (module docstring)."""

    blanking_ms: float = 3.0
    """Artefact blanking from the stimulus onset: pulse (≤ 0.5 ms) plus amplifier recovery
    (step 2: 2–4 ms)."""
    highpass_cutoff_Hz: float = 20.0
    """Removes motion artefact and DC (step 3: ≈ 20 Hz)."""
    highpass_order: int = 2
    """Butterworth order (step 3: 2nd order)."""
    window_start_ms: float = 4.0
    """Feature window start: the deltoid M-wave begins 3–6 ms after the stimulus."""
    window_end_ms: float = 18.0
    """Feature window end: the M-wave lasts 10–15 ms; a window ending much later only adds
    noise and volitional EMG (typical: 20–25 ms; 18 ms measured better on the simulated
    deltoid, whose wave spans about 3–12 ms)."""
    pef_enabled: bool = False
    """Stimulus-locked prediction-error filter on (for subjects with volitional activity)."""
    pef_order: int = 3
    """Previous frames the predictor uses, M (step 4: 2–3, default 3)."""
    pef_step: float = 0.1
    """Normalised-LMS step μ (step 4: 0.01–0.1). 0.1 measured as accurate as 0.05
    under volitional EMG on the simulated subject and recovers from a step twice as fast."""
    pef_regularisation_V2: float = 1e-12
    """δ in the NLMS normalisation ‖x‖² + δ: (1 µV)², below any real frame's energy."""
    input_range_V: float = DEFAULT_INPUT_RANGE_V
    saturation_fraction: float = 0.99
    """A sample at or beyond this fraction of the input range counts as clipped."""
    flat_ptp_V: float = 1e-6
    """Peak-to-peak after blanking below this is a flat channel: a live electrode shows at
    least the amplifier noise of a few µV RMS (tens of µV peak-to-peak)."""
    sample_rate_Hz: float = EMG_SAMPLE_RATE_HZ
    frame_samples: int = EMG_FRAME_SAMPLES

    def __post_init__(self) -> None:
        for name in (
            "blanking_ms",
            "highpass_cutoff_Hz",
            "window_end_ms",
            "pef_regularisation_V2",
            "input_range_V",
            "flat_ptp_V",
            "sample_rate_Hz",
        ):
            object.__setattr__(self, name, positive(name, getattr(self, name)))
        integer_within("highpass_order", self.highpass_order, 1, 8)
        integer_within("pef_order", self.pef_order, 1, MAX_PEF_ORDER)
        integer_within("frame_samples", self.frame_samples, 16, 1 << 16)
        if not isinstance(self.pef_enabled, bool):
            raise ParameterError("pef_enabled", f"must be true or false, got {self.pef_enabled!r}")
        step = finite("pef_step", self.pef_step)
        if not 0.0 < step < 2.0:
            raise ParameterError("pef_step", f"NLMS converges for 0 < μ < 2, got {step:g}")
        object.__setattr__(self, "pef_step", step)
        fraction = within("saturation_fraction", self.saturation_fraction, 0.0, 1.0, low_open=True)
        object.__setattr__(self, "saturation_fraction", fraction)
        nyquist = 0.5 * self.sample_rate_Hz
        if self.highpass_cutoff_Hz >= nyquist:
            raise ParameterError(
                "highpass_cutoff_Hz", f"must lie below the Nyquist frequency {nyquist:g} Hz"
            )
        start = finite("window_start_ms", self.window_start_ms)
        object.__setattr__(self, "window_start_ms", start)
        frame_ms = 1000.0 * self.frame_samples / self.sample_rate_Hz
        if start < self.blanking_ms:
            raise ParameterError(
                "window_start_ms",
                f"must not start inside the blanking ({self.blanking_ms:g} ms), got {start:g}",
            )
        if self.window_end_ms > frame_ms or self.blanking_ms >= frame_ms:
            raise ParameterError(
                "window_end_ms",
                f"must end inside the {frame_ms:g} ms frame, got {self.window_end_ms:g}",
            )
        if self.window_samples[1] - self.window_samples[0] < 1:
            raise ParameterError("window_end_ms", "the window must hold at least one sample")

    def _sample(self, t_ms: float) -> int:
        return round(t_ms * 1e-3 * self.sample_rate_Hz)

    @property
    def blanking_samples(self) -> int:
        """n_b: samples 0 … n_b − 1 are blanked."""
        return self._sample(self.blanking_ms)

    @property
    def window_samples(self) -> tuple[int, int]:
        """[n_1, n_2[ of the feature window."""
        return self._sample(self.window_start_ms), self._sample(self.window_end_ms)


@dataclass(frozen=True, slots=True)
class EmgCalibration:
    """The calibrated feature range of one muscle: λ_base at the λ-control floor
    (no recruitment), λ_max at full recruitment, both in volts of mean rectified value."""

    lambda_base_V: float
    lambda_max_V: float

    def __post_init__(self) -> None:
        base = finite("lambda_base_V", self.lambda_base_V)
        top = finite("lambda_max_V", self.lambda_max_V)
        if base < 0.0:
            raise ParameterError("lambda_base_V", f"must not be negative, got {base:g}")
        if top <= base:
            raise ParameterError(
                "lambda_max_V", f"must exceed lambda_base_V ({base:g} V), got {top:g}"
            )
        object.__setattr__(self, "lambda_base_V", base)
        object.__setattr__(self, "lambda_max_V", top)


@dataclass(frozen=True, slots=True)
class EmgEstimate:
    """λ̂ of one frame. ``lambda_hat`` and ``feature`` are NaN when ``valid`` is False."""

    lambda_hat: float
    feature: float
    """Mean rectified value over the window, volts."""
    valid: bool
    reason: FrameStatus


def frame_operator(params: EmgParams) -> np.ndarray:
    """Blanking, referencing and high-pass of steps 2–3 as one (|W| × N) matrix.

    The Butterworth filter with zero initial state is the lower-triangular Toeplitz matrix of
    its impulse response; the blanking/referencing map is x ↦ (x − x[n_b]) on n ≥ n_b, 0 before.
    """
    from scipy.linalg import toeplitz  # noqa: PLC0415 - scipy only when a pipeline is built
    from scipy.signal import butter, sosfilt  # noqa: PLC0415

    n = params.frame_samples
    nb = params.blanking_samples
    sos = butter(
        params.highpass_order,
        params.highpass_cutoff_Hz,
        btype="highpass",
        fs=params.sample_rate_Hz,
        output="sos",
    )
    impulse = np.zeros(n)
    impulse[0] = 1.0
    highpass = toeplitz(sosfilt(sos, impulse), np.zeros(n))
    blank = np.eye(n)
    blank[:, nb] -= 1.0
    blank[:nb, :] = 0.0
    start, end = params.window_samples
    return np.ascontiguousarray((highpass @ blank)[start:end])


def wave_feature(feature: float, floor: float) -> float:
    """The M-wave's part of a feature over a noise ``floor`` (both mean rectified values):
    √(feature² − floor²), 0 at or below the floor.

    Independent noise adds to the wave in power; for the mean rectified value this holds
    approximately (exactly for the root mean square): with white noise a tenth of the wave's
    peak, 0.1, 0.2 and 0.5 of the wave read 0.10, 0.22 and 0.52 against 0.03, 0.11 and 0.42
    for feature − floor.
    """
    return math.sqrt(max(feature * feature - floor * floor, 0.0))


_INVALID_LAMBDA = math.nan


class EmgEstimator:
    """Frame → λ̂ for one muscle, with the prediction-error filter's state (module docstring).

    Invalid frames change no state: they neither enter the predictor's history nor adapt it.
    """

    __slots__ = (
        "_base",
        "_count",
        "_history",
        "_inv_width",
        "_nb",
        "_operator",
        "_sat_level",
        "_scale",
        "_weights",
        "calibration",
        "params",
    )

    def __init__(self, params: EmgParams, calibration: EmgCalibration) -> None:
        self.params = params
        self._operator = frame_operator(params)
        self._nb = params.blanking_samples
        self._sat_level = params.saturation_fraction * params.input_range_V
        width = self._operator.shape[0]
        self._inv_width = 1.0 / width
        self._history = np.zeros((params.pef_order, width))
        self._weights = np.zeros((params.pef_order, width))
        self._count = 0
        self.set_calibration(calibration)
        self.reset()

    def set_calibration(self, calibration: EmgCalibration) -> None:
        """Use a new calibrated range from the next frame on (the predictor state is kept)."""
        self.calibration = calibration
        self._base = calibration.lambda_base_V
        self._scale = 1.0 / wave_feature(calibration.lambda_max_V, calibration.lambda_base_V)

    def reset(self) -> None:
        """Forget the predictor's history; weights restart as the plain average 1/M."""
        self._history.fill(0.0)
        self._weights.fill(1.0 / self.params.pef_order)
        self._count = 0

    def _invalid(self, reason: FrameStatus) -> EmgEstimate:
        return EmgEstimate(_INVALID_LAMBDA, _INVALID_LAMBDA, False, reason)

    def check(self, frame: np.ndarray | None) -> FrameStatus:
        """Validity of a frame (step 1), without touching any state."""
        if frame is None:
            return FrameStatus.MISSING
        if not isinstance(frame, np.ndarray) or frame.shape != (self.params.frame_samples,):
            return FrameStatus.WRONG_LENGTH
        if not math.isfinite(float(frame.sum())):
            return FrameStatus.NON_FINITE
        tail = frame[self._nb :]
        high, low = float(tail.max()), float(tail.min())
        if high >= self._sat_level or low <= -self._sat_level:
            return FrameStatus.SATURATED
        if high - low < self.params.flat_ptp_V:
            return FrameStatus.FLAT
        return FrameStatus.OK

    def step(self, frame: np.ndarray | None) -> EmgEstimate:
        """λ̂ of this frame (steps 1–6 of the module docstring)."""
        status = self.check(frame)
        if status is not FrameStatus.OK:
            return self._invalid(status)
        filtered = self._operator @ frame
        if self.params.pef_enabled:
            filtered = self._predict_m_wave(filtered)
        feature = float(np.add.reduce(np.abs(filtered))) * self._inv_width
        lam = wave_feature(feature, self._base) * self._scale
        return EmgEstimate(min(max(lam, 0.0), 1.0), feature, True, FrameStatus.OK)

    def _predict_m_wave(self, filtered: np.ndarray) -> np.ndarray:
        """NLMS prediction from the previous M frames (step 4); returns the M-wave estimate.

        Until M frames have been seen there is nothing to predict from, and the frame itself
        stands in for the estimate.
        """
        history, weights = self._history, self._weights
        order = self.params.pef_order
        if self._count < order:
            estimate = filtered
        else:
            estimate = np.einsum("mn,mn->n", weights, history)
            error = filtered - estimate
            power = np.einsum("mn,mn->n", history, history)
            power += self.params.pef_regularisation_V2
            # Clipping ε to ±‖x‖ bounds every weight's change to μ per frame. Without it a jump
            # of the wave (from no recruitment to full) against old frames of tiny power throws
            # the weights far off, and the estimate overshoots many times over for tens of frames.
            reach = np.sqrt(power)
            np.clip(error, -reach, reach, out=error)
            weights += (self.params.pef_step * error / power) * history
        history[1:] = history[:-1]
        history[0] = filtered
        self._count += 1
        return estimate
