"""λ-range calibration (Klauer's ``EC_LambdaRange_AutoCal``): a pure state machine per tick Ta.

Open-loop v at a non-contractive level (baseline: the feature's noise floor λ_base), then a ramp
up to v_peak and back down. From the (v, feature) pairs: λ_base, λ_max (the feature levels that
normalise λ̂), a recruitment-curve estimate rc(v) (threshold, saturation, shape by
:func:`~control_core.recruitment.fit_recruitment_curve`) and the hysteresis between the up and
the down ramp. The stepping contract, the output and the failure record are those of
:mod:`control_core.calibration`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from control_core.calibration import (
    KLAUER_TICKS_PER_SECOND,
    STIMULATION_OFF,
    CalibrationFailure,
    CalibrationOutput,
    Phase,
    measured,
)
from control_core.errors import ParameterError
from control_core.fitting import FitRequest
from control_core.recruitment import (
    RecruitmentCurve,
    RecruitmentShape,
    fit_best_recruitment_curve,
    fit_recruitment_curve,
)
from control_core.validation import finite, fraction, from_mapping, integer_at_least

V_NON_CONTRACTIVE = 0.05
"""``v_NonContractive``: pulses that evoke a measurable artefact floor but no contraction."""


DEFAULT_MIN_RESPONSE_SNR = 5.0
"""The fitted recruitment amplitude must exceed this many baseline noise SDs by default."""


@dataclass(frozen=True, slots=True)
class LambdaRangeParams:
    """The open-loop sequence and the acceptance criteria of the λ-range calibration.

    Defaults follow ``EC_LambdaRange_AutoCal``: 2 s at v_NC, ramp to 1 over 3 s, back
    over 1 s (27 ticks per second).
    """

    v_baseline: float = V_NON_CONTRACTIVE
    v_peak: float = 1.0
    baseline_ticks: int = 2 * KLAUER_TICKS_PER_SECOND
    ramp_up_ticks: int = 3 * KLAUER_TICKS_PER_SECOND
    ramp_down_ticks: int = 1 * KLAUER_TICKS_PER_SECOND
    baseline_skip_ticks: int = 1
    """Leading baseline samples left out of λ_base (Klauer skips one: filter start-up)."""
    shape: RecruitmentShape | None = None
    """Shape to fit; None fits every shape and keeps the one with the smallest RMSE."""
    min_response_snr: float = DEFAULT_MIN_RESPONSE_SNR
    """The fitted recruitment amplitude must exceed this many baseline noise SDs."""
    min_plateau_samples: int = 5
    """Up-ramp samples required at or above the fitted saturation (≈ 0.2 s: saturation reached)."""
    min_r_squared: float = 0.8
    """Below this the ramp data do not look like a monotone recruitment curve."""
    max_invalid_fraction: float = 0.1

    def __post_init__(self) -> None:
        v_baseline = finite("v_baseline", self.v_baseline)
        v_peak = finite("v_peak", self.v_peak)
        if not 0.0 <= v_baseline < 1.0:
            raise ParameterError("v_baseline", f"needs 0 <= v_baseline < 1, got {v_baseline:g}")
        if not v_baseline < v_peak <= 1.0:
            raise ParameterError("v_peak", f"needs v_baseline < v_peak <= 1, got {v_peak:g}")
        baseline = integer_at_least("baseline_ticks", self.baseline_ticks, 3)
        integer_at_least("ramp_up_ticks", self.ramp_up_ticks, 4)
        integer_at_least("ramp_down_ticks", self.ramp_down_ticks, 4)
        skip = integer_at_least("baseline_skip_ticks", self.baseline_skip_ticks, 0)
        if baseline - skip < 2:
            raise ParameterError("baseline_skip_ticks", "must leave at least 2 baseline samples")
        if self.shape is not None:
            try:
                object.__setattr__(self, "shape", RecruitmentShape(self.shape))
            except ValueError:
                raise ParameterError("shape", f"unknown recruitment shape {self.shape!r}") from None
        if finite("min_response_snr", self.min_response_snr) <= 0.0:
            raise ParameterError("min_response_snr", "must be positive")
        integer_at_least("min_plateau_samples", self.min_plateau_samples, 0)
        fraction("min_r_squared", self.min_r_squared)
        fraction("max_invalid_fraction", self.max_invalid_fraction)
        object.__setattr__(self, "v_baseline", v_baseline)
        object.__setattr__(self, "v_peak", v_peak)

    @property
    def total_ticks(self) -> int:
        """Ticks with stimulation; the machine needs one more to receive the last response."""
        return self.baseline_ticks + self.ramp_up_ticks + self.ramp_down_ticks

    def schedule(self, n: int) -> tuple[float, Phase]:
        """The open-loop intensity and phase of tick n < total_ticks."""
        if n < self.baseline_ticks:
            return self.v_baseline, Phase.BASELINE
        n -= self.baseline_ticks
        span = self.v_peak - self.v_baseline
        if n < self.ramp_up_ticks:
            return self.v_baseline + span * (n + 1) / self.ramp_up_ticks, Phase.RAMP_UP
        n -= self.ramp_up_ticks
        return self.v_peak - span * (n + 1) / self.ramp_down_ticks, Phase.RAMP_DOWN

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict; inverse of :meth:`from_dict`."""
        out = asdict(self)
        out["shape"] = None if self.shape is None else self.shape.value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LambdaRangeParams:
        """Build from a dict; an unknown field is a ParameterError."""
        return from_mapping(cls, data)


@dataclass(frozen=True, slots=True)
class LambdaRangeResult:
    """λ-range calibration of one muscle: normalisation levels, rc estimate, quality, raw data.

    λ̃ = (feature − lambda_base)/(lambda_max − lambda_base); ``curve`` is rc
    in those normalised units (λ_max = 1) over v.
    """

    lambda_base: float
    """Mean baseline feature: the noise floor (feature units)."""
    noise_std: float
    """Baseline feature standard deviation (feature units)."""
    lambda_max: float
    """λ_base + the fitted recruitment amplitude (feature units). Unlike Klauer's max(λ̂), it is
    not biased upward by the noise (≈ +2.5 SD over ~100 samples)."""
    feature_max_observed: float
    """Klauer's λ_max: the largest feature on the ramps (feature units)."""
    snr: float
    """(λ_max − λ_base)/noise_std."""
    curve: RecruitmentCurve
    """rc(v) fitted to both ramps, normalised (λ_max = 1)."""
    fit_rmse: float
    """RMSE of that fit, normalised units."""
    fit_r_squared: float
    up_curve: RecruitmentCurve
    """rc fitted to the up ramp alone (normalised)."""
    down_curve: RecruitmentCurve
    """rc fitted to the down ramp alone (normalised)."""
    hysteresis_v: float
    """v at half recruitment on the up ramp minus that on the down ramp (> 0: the muscle
    responds at lower v on the way down, e.g. potentiation)."""
    v: tuple[float, ...]
    """Raw data: the intensity of each recorded pulse."""
    feature: tuple[float | None, ...]
    """Raw data: the feature it evoked (None = invalid)."""
    phase: tuple[str, ...]
    """Raw data: the phase of each pulse."""
    params: LambdaRangeParams

    def normalise(self, feature: float) -> float:
        """λ̃ = (feature − λ_base)/(λ_max − λ_base)."""
        return (feature - self.lambda_base) / (self.lambda_max - self.lambda_base)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict."""
        return {
            "lambda_base": self.lambda_base,
            "noise_std": self.noise_std,
            "lambda_max": self.lambda_max,
            "feature_max_observed": self.feature_max_observed,
            "snr": self.snr,
            "curve": self.curve.to_dict(),
            "fit_rmse": self.fit_rmse,
            "fit_r_squared": self.fit_r_squared,
            "up_curve": self.up_curve.to_dict(),
            "down_curve": self.down_curve.to_dict(),
            "hysteresis_v": self.hysteresis_v,
            "v": list(self.v),
            "feature": list(self.feature),
            "phase": list(self.phase),
            "params": self.params.to_dict(),
        }


class _RangeRejectedError(Exception):
    """Internal: the data cannot give a calibration; carries the phase and the reason."""

    def __init__(self, phase: Phase, reason: str) -> None:
        super().__init__(reason)
        self.phase = phase
        self.reason = reason


def _normalised_curve(curve: RecruitmentCurve, amplitude: float) -> RecruitmentCurve:
    return RecruitmentCurve(
        curve.shape, curve.threshold, curve.saturation, curve.lambda_max / amplitude
    )


def estimate_lambda_range(
    v: tuple[float, ...],
    feature: tuple[float | None, ...],
    phase: tuple[str, ...],
    params: LambdaRangeParams,
) -> LambdaRangeResult:
    """The analysis of :class:`LambdaRangeCalibration`, usable offline on recorded pairs.

    Raises ParameterError("feature", reason) when the data cannot give a calibration.
    """
    try:
        return _estimate(v, feature, phase, params)
    except _RangeRejectedError as rejected:
        raise ParameterError("feature", rejected.reason) from None


def _estimate(
    v: tuple[float, ...],
    feature: tuple[float | None, ...],
    phase: tuple[str, ...],
    params: LambdaRangeParams,
) -> LambdaRangeResult:
    v_arr = np.asarray(v, dtype=np.float64)
    valid = np.array([f is not None for f in feature])
    f_arr = np.array([np.nan if f is None else f for f in feature], dtype=np.float64)
    phase_arr = np.asarray(phase)
    if valid.size and 1.0 - np.mean(valid) > params.max_invalid_fraction:
        raise _RangeRejectedError(
            Phase.RAMP_UP,
            f"{100 * (1 - np.mean(valid)):.0f} % of eEMG features were invalid: check the "
            "electrodes and the amplifier, then redo",
        )
    base_mask = (phase_arr == Phase.BASELINE) & valid
    base_mask[: params.baseline_skip_ticks] = False
    if np.count_nonzero(base_mask) < 2:
        raise _RangeRejectedError(Phase.BASELINE, "too few valid baseline features")
    lambda_base = float(np.mean(f_arr[base_mask]))
    noise_std = float(np.std(f_arr[base_mask], ddof=1))

    up = (phase_arr == Phase.RAMP_UP) & valid
    down = (phase_arr == Phase.RAMP_DOWN) & valid
    ramps = up | down
    x, y = v_arr[ramps], f_arr[ramps] - lambda_base
    if float(np.max(y, initial=0.0)) <= 0.0:
        raise _RangeRejectedError(
            Phase.RAMP_UP,
            "no response above the baseline: electrode off or stimulation not reaching the "
            "muscle; check electrodes and the charge map",
        )
    shapes = tuple(RecruitmentShape) if params.shape is None else (params.shape,)
    fit = fit_best_recruitment_curve(x, y, shapes)
    amplitude = fit.curve.lambda_max
    snr = amplitude / noise_std if noise_std > 0.0 else math.inf
    if snr < params.min_response_snr:
        raise _RangeRejectedError(
            Phase.RAMP_UP,
            f"no response above the baseline (amplitude {snr:.1f} noise SDs < "
            f"{params.min_response_snr:g}): electrode off or intensity too low",
        )
    if fit.r_squared < params.min_r_squared:
        raise _RangeRejectedError(
            Phase.RAMP_UP,
            f"the ramp data do not follow a recruitment curve (r² = {fit.r_squared:.2f} < "
            f"{params.min_r_squared:g}): movement or volitional activity? Redo at rest",
        )
    plateau = int(np.count_nonzero(v_arr[up] >= fit.curve.saturation))
    if plateau < params.min_plateau_samples:
        raise _RangeRejectedError(
            Phase.RAMP_UP,
            f"saturation not reached: only {plateau} up-ramp pulses at or above the estimated "
            f"saturation v = {fit.curve.saturation:.2f}; raise v_peak or the charge map",
        )
    shape = fit.curve.shape
    up_fit = fit_recruitment_curve(v_arr[up], f_arr[up] - lambda_base, shape)
    down_fit = fit_recruitment_curve(v_arr[down], f_arr[down] - lambda_base, shape)
    up_curve = _normalised_curve(up_fit.curve, amplitude)
    down_curve = _normalised_curve(down_fit.curve, amplitude)
    hysteresis = up_curve.inverse(0.5 * up_curve.lambda_max) - down_curve.inverse(
        0.5 * down_curve.lambda_max
    )
    return LambdaRangeResult(
        lambda_base=lambda_base,
        noise_std=noise_std,
        lambda_max=lambda_base + amplitude,
        feature_max_observed=float(np.max(f_arr[ramps])),
        snr=snr,
        curve=RecruitmentCurve(shape, fit.curve.threshold, fit.curve.saturation, 1.0),
        fit_rmse=fit.rmse / amplitude,
        fit_r_squared=fit.r_squared,
        up_curve=up_curve,
        down_curve=down_curve,
        hysteresis_v=hysteresis,
        v=tuple(float(x) for x in v),
        feature=tuple(feature),
        phase=tuple(str(p) for p in phase),
        params=params,
    )


class LambdaRangeCalibration:
    """State machine of the λ-range calibration (module docstring).

    State: the tick counter n and the recorded (v, feature, phase) triples. At tick n it outputs
    the scheduled v(n) and records the feature received at tick n + 1 against v(n).
    """

    PROCEDURE = "lambda_range"

    def __init__(self, params: LambdaRangeParams | None = None, *, defer_fit: bool = False) -> None:
        """``defer_fit``: hand the fit out as a fit request (module docstring) instead of
        computing it inside the step that completes the data."""
        self._params = LambdaRangeParams() if params is None else params
        self._defer_fit = defer_fit
        self._n = 0
        self._v: list[float] = []
        self._feature: list[float | None] = []
        self._phase: list[str] = []
        self._request: FitRequest | None = None
        self._final: CalibrationOutput | None = None

    @property
    def params(self) -> LambdaRangeParams:
        return self._params

    def step(self, feature: float | None, valid: bool = True) -> CalibrationOutput:
        """One tick: the feature evoked by the previous tick's pulse in, this tick's v out."""
        if self._final is not None:
            return self._final
        p = self._params
        if self._n > 0:  # tick 0's feature answers a pulse from before the procedure
            self._feature.append(measured(feature, valid))
        if self._n < p.total_ticks:
            v, phase = p.schedule(self._n)
            self._v.append(v)
            self._phase.append(phase.value)
            self._n += 1
            return CalibrationOutput(v=v, phase=phase.value, done=False)
        request = None
        if self._request is None:
            data = (tuple(self._v), tuple(self._feature), tuple(self._phase), p)
            request = self._request = FitRequest(self.PROCEDURE, _analyse_lambda_range, data)
            if not self._defer_fit:
                self._final = _lambda_range_outcome(request.run())
                return self._final
        return CalibrationOutput(
            v=STIMULATION_OFF,
            phase=Phase.FITTING.value,
            done=False,
            fit_request=request,
            waiting=True,
        )

    def complete(self, request: FitRequest, value: LambdaRangeResult | CalibrationFailure) -> None:
        """The value of this machine's fit request: the next step returns the final output."""
        if request is not self._request or self._final is not None:
            raise ValueError("not the fit request this calibration waits for")
        self._final = _lambda_range_outcome(value)


def _lambda_range_outcome(value: LambdaRangeResult | CalibrationFailure) -> CalibrationOutput:
    """The final output of a λ-range calibration whose fit gave ``value``."""
    if isinstance(value, CalibrationFailure):
        return CalibrationOutput(
            v=STIMULATION_OFF, phase=Phase.ABORTED.value, done=True, failure=value
        )
    return CalibrationOutput(v=STIMULATION_OFF, phase=Phase.DONE.value, done=True, result=value)


def _analyse_lambda_range(
    v: tuple[float, ...],
    feature: tuple[float | None, ...],
    phase: tuple[str, ...],
    params: LambdaRangeParams,
) -> LambdaRangeResult | CalibrationFailure:
    """The λ-range calibration's fit request: its result, or why the data give none."""
    try:
        return _estimate(v, feature, phase, params)
    except _RangeRejectedError as rejected:
        return CalibrationFailure(
            procedure=LambdaRangeCalibration.PROCEDURE,
            phase=rejected.phase.value,
            reason=rejected.reason,
            data={
                "v": list(v),
                "feature": list(feature),
                "phase": list(phase),
                "params": params.to_dict(),
            },
        )
