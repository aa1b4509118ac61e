"""Static recruitment curves rc(x) and their least-squares fit.

The recruitment function rc maps stimulation intensity to muscular recruitment λ. It has "a
threshold, a saturation and an approximatively linear behaviour in between" (paper, Sec. III-A,
Fig. 2). docs/control-core.md parametrises it per muscle as

    rc(x) = λ_max · s(u),   u = (x − threshold) / (saturation − threshold),

with a smooth step s: [0, 1] → [0, 1], s(u) = 0 for u ≤ 0 and s(u) = 1 for u ≥ 1, so for every
shape rc(threshold) = 0 and rc(saturation) = λ_max exactly:

- RAISED_COSINE:  s(u) = ½ − ½ cos(π u)     (Klauer's demo muscle in OpenRTDynamics)
- CLIPPED_LINEAR: s(u) = u
- LOGISTIC:       s(u) = (L(u) − L(0)) / (L(1) − L(0)),  L(u) = 1 / (1 + exp(−(u − ½)/w)),
                  w = ½ / ln 19: threshold and saturation are the 5 % and 95 % points of the
                  underlying logistic L, which is then rescaled affinely so that the curve is
                  exactly 0 at threshold and λ_max at saturation. Its slope at the corners is 0.19
                  of its peak slope: soft knees.

The intensity unit is generic (normalised v, or pulse charge in nC); the curve does not care.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from control_core.errors import ParameterError
from control_core.validation import finite, from_mapping


class RecruitmentShape(StrEnum):
    """The smooth step s(u) between threshold and saturation (module docstring)."""

    RAISED_COSINE = "raised_cosine"
    CLIPPED_LINEAR = "clipped_linear"
    LOGISTIC = "logistic"


LOGISTIC_TAIL_FRACTION = 0.05
"""Threshold and saturation of the logistic are its 5 % and 95 % points (module docstring)."""

_LOGISTIC_WIDTH = 0.5 / math.log((1.0 - LOGISTIC_TAIL_FRACTION) / LOGISTIC_TAIL_FRACTION)
_LOGISTIC_SPAN = 1.0 - 2.0 * LOGISTIC_TAIL_FRACTION  # L(1) − L(0) for the symmetric logistic


def _coerce_shape(value: object) -> RecruitmentShape:
    try:
        return RecruitmentShape(value)  # type: ignore[arg-type]  # any object: a non-member raises
    except ValueError:
        allowed = ", ".join(s.value for s in RecruitmentShape)
        raise ParameterError(
            "shape", f"unknown recruitment shape {value!r}; use {allowed}"
        ) from None


def _step(shape: RecruitmentShape, u: float) -> float:
    """s(u) on [0, 1] (the caller clips u)."""
    if shape is RecruitmentShape.RAISED_COSINE:
        return 0.5 - 0.5 * math.cos(math.pi * u)
    if shape is RecruitmentShape.CLIPPED_LINEAR:
        return u
    logistic = 1.0 / (1.0 + math.exp(-(u - 0.5) / _LOGISTIC_WIDTH))
    return (logistic - LOGISTIC_TAIL_FRACTION) / _LOGISTIC_SPAN


def _step_slope(shape: RecruitmentShape, u: float) -> float:
    """ds/du on ]0, 1[."""
    if shape is RecruitmentShape.RAISED_COSINE:
        return 0.5 * math.pi * math.sin(math.pi * u)
    if shape is RecruitmentShape.CLIPPED_LINEAR:
        return 1.0
    logistic = 1.0 / (1.0 + math.exp(-(u - 0.5) / _LOGISTIC_WIDTH))
    return logistic * (1.0 - logistic) / (_LOGISTIC_WIDTH * _LOGISTIC_SPAN)


def _step_inverse(shape: RecruitmentShape, s: float) -> float:
    """u in [0, 1] with s(u) = s, for s in [0, 1]."""
    if shape is RecruitmentShape.RAISED_COSINE:
        return math.acos(1.0 - 2.0 * s) / math.pi
    if shape is RecruitmentShape.CLIPPED_LINEAR:
        return s
    logistic = LOGISTIC_TAIL_FRACTION + _LOGISTIC_SPAN * s
    return 0.5 + _LOGISTIC_WIDTH * math.log(logistic / (1.0 - logistic))


def _step_array(shape: RecruitmentShape, u: np.ndarray) -> np.ndarray:
    """Vectorised s(clip(u, 0, 1)), used by the fit."""
    u = np.clip(u, 0.0, 1.0)
    if shape is RecruitmentShape.RAISED_COSINE:
        return 0.5 - 0.5 * np.cos(np.pi * u)
    if shape is RecruitmentShape.CLIPPED_LINEAR:
        return u
    logistic = 1.0 / (1.0 + np.exp(-(u - 0.5) / _LOGISTIC_WIDTH))
    return (logistic - LOGISTIC_TAIL_FRACTION) / _LOGISTIC_SPAN


@dataclass(frozen=True, slots=True)
class RecruitmentCurve:
    """rc(x) = λ_max · s((x − threshold)/(saturation − threshold)) (paper Fig. 2).

    Monotone non-decreasing, 0 for x ≤ threshold, λ_max for x ≥ saturation.
    """

    shape: RecruitmentShape
    threshold: float
    """Intensity where recruitment starts (rc = 0 at and below it)."""
    saturation: float
    """Intensity where recruitment reaches λ_max (> threshold)."""
    lambda_max: float = 1.0
    """Full recruitment, in the λ unit (1 = normalised)."""

    def __post_init__(self) -> None:
        # Frozen: coercion of a shape given as its string value must bypass __setattr__.
        object.__setattr__(self, "shape", _coerce_shape(self.shape))
        threshold = finite("threshold", self.threshold)
        saturation = finite("saturation", self.saturation)
        lambda_max = finite("lambda_max", self.lambda_max)
        if saturation <= threshold:
            raise ParameterError(
                "saturation", f"must exceed threshold ({threshold:g}), got {saturation:g}"
            )
        if lambda_max <= 0.0:
            raise ParameterError("lambda_max", f"must be positive, got {lambda_max:g}")
        object.__setattr__(self, "threshold", threshold)
        object.__setattr__(self, "saturation", saturation)
        object.__setattr__(self, "lambda_max", lambda_max)

    @property
    def width(self) -> float:
        """saturation − threshold."""
        return self.saturation - self.threshold

    @property
    def max_slope(self) -> float:
        """max over x of rc′(x): the gain to design against for robust stability."""
        peak = {
            RecruitmentShape.RAISED_COSINE: 0.5 * math.pi,
            RecruitmentShape.CLIPPED_LINEAR: 1.0,
            RecruitmentShape.LOGISTIC: 0.25 / (_LOGISTIC_WIDTH * _LOGISTIC_SPAN),
        }[self.shape]
        return self.lambda_max * peak / self.width

    def __call__(self, x: float) -> float:
        """rc(x) in [0, λ_max]."""
        u = (x - self.threshold) / self.width
        if u <= 0.0:
            return 0.0
        if u >= 1.0:
            return self.lambda_max
        return self.lambda_max * _step(self.shape, u)

    def values(self, x: np.ndarray) -> np.ndarray:
        """rc over an array of intensities."""
        u = (np.asarray(x, dtype=np.float64) - self.threshold) / self.width
        return self.lambda_max * _step_array(self.shape, u)

    def slope(self, x: float) -> float:
        """rc′(x); 0 outside ]threshold, saturation[ (one-sided values at the corners)."""
        u = (x - self.threshold) / self.width
        if u <= 0.0 or u >= 1.0:
            return 0.0
        return self.lambda_max * _step_slope(self.shape, u) / self.width

    def inverse(self, lam: float) -> float:
        """Smallest x with rc(x) = lam, lam clipped to [0, λ_max].

        rc is 0 on the whole half-line x ≤ threshold; for lam ≤ 0 this returns threshold (the
        edge of the dead zone), which is what a feed-forward or calibration needs.
        """
        s = min(max(lam / self.lambda_max, 0.0), 1.0)
        # Clip u: rounding in the logistic's log can land a hair outside [0, 1].
        u = min(max(_step_inverse(self.shape, s), 0.0), 1.0)
        return self.threshold + self.width * u

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict; inverse of :meth:`from_dict`."""
        out = asdict(self)
        out["shape"] = self.shape.value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RecruitmentCurve:
        """Build from :meth:`to_dict` output; an unknown field is a ParameterError."""
        return from_mapping(cls, data)


@dataclass(frozen=True, slots=True)
class RecruitmentFit:
    """A least-squares recruitment-curve estimate and its quality on the data it came from."""

    curve: RecruitmentCurve
    rmse: float
    """Root-mean-square residual, in the λ unit of the data."""
    r_squared: float
    """Coefficient of determination 1 − SS_res/SS_tot (1 = perfect)."""
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict."""
        return {
            "curve": self.curve.to_dict(),
            "rmse": self.rmse,
            "r_squared": self.r_squared,
            "n_samples": self.n_samples,
        }


MIN_FIT_SAMPLES = 4
"""Three curve parameters need at least one more sample than unknowns."""

_MIN_WIDTH_FRACTION = 1e-3
"""Lower bound of saturation − threshold, relative to the data's x span (keeps the fit regular)."""


def fit_recruitment_curve(
    x: np.ndarray,
    lam: np.ndarray,
    shape: RecruitmentShape = RecruitmentShape.RAISED_COSINE,
) -> RecruitmentFit:
    """Least-squares fit of threshold, saturation and λ_max of rc(x) to (x, λ) samples.

    Minimises Σ (λ_j − rc(x_j))² over (threshold, width = saturation − threshold, λ_max) with
    scipy's trust-region-reflective solver, from several starting points (the clipped shapes make
    the cost piecewise smooth with flat regions, so one start can stall).
    """
    shape = _coerce_shape(shape)
    x = np.asarray(x, dtype=np.float64).ravel()
    lam = np.asarray(lam, dtype=np.float64).ravel()
    if x.shape != lam.shape:
        raise ParameterError("lam", f"needs as many samples as x ({x.size}), got {lam.size}")
    if x.size < MIN_FIT_SAMPLES:
        raise ParameterError("x", f"needs at least {MIN_FIT_SAMPLES} samples, got {x.size}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(lam))):
        raise ParameterError("x", "samples must be finite")
    x_lo, x_hi = float(np.min(x)), float(np.max(x))
    span = x_hi - x_lo
    lam_top = float(np.max(lam))
    if span <= 0.0:
        raise ParameterError("x", "needs at least two distinct intensities")
    if lam_top <= 0.0:
        raise ParameterError("lam", "no positive recruitment in the data: nothing to fit")

    def residuals(p: np.ndarray) -> np.ndarray:
        return p[2] * _step_array(shape, (x - p[0]) / p[1]) - lam

    min_width = _MIN_WIDTH_FRACTION * span
    lower = np.array([x_lo - span, min_width, 1e-9 * lam_top])
    upper = np.array([x_hi, 2.0 * span, 4.0 * lam_top])
    # Starts from the 10 %/90 % crossings of the sorted data and from the whole span.
    order = np.argsort(x)
    xs, ls = x[order], lam[order]
    first_10 = xs[np.argmax(ls >= 0.1 * lam_top)]
    first_90 = xs[np.argmax(ls >= 0.9 * lam_top)]
    starts = [
        (first_10, max(first_90 - first_10, min_width), lam_top),
        (x_lo, span, lam_top),
        (x_lo + 0.25 * span, 0.5 * span, lam_top),
    ]
    from scipy.optimize import least_squares  # noqa: PLC0415 - scipy only when a fit runs

    results = [
        least_squares(
            residuals,
            np.clip(np.array(start, dtype=np.float64), lower, upper),
            bounds=(lower, upper),
            method="trf",
        )
        for start in starts
    ]
    best = min(results, key=lambda result: result.cost)
    threshold, width, lambda_max = (float(v) for v in best.x)
    res = residuals(best.x)
    ss_res = float(np.sum(res**2))
    ss_tot = float(np.sum((lam - np.mean(lam)) ** 2))
    return RecruitmentFit(
        curve=RecruitmentCurve(shape, threshold, threshold + width, lambda_max),
        rmse=math.sqrt(ss_res / lam.size),
        r_squared=1.0 - ss_res / ss_tot if ss_tot > 0.0 else 0.0,
        n_samples=int(lam.size),
    )


def fit_best_recruitment_curve(
    x: np.ndarray,
    lam: np.ndarray,
    shapes: tuple[RecruitmentShape, ...] = tuple(RecruitmentShape),
) -> RecruitmentFit:
    """Fit every shape in ``shapes`` and return the fit with the smallest RMSE."""
    if not shapes:
        raise ParameterError("shapes", "needs at least one shape")
    fits = [fit_recruitment_curve(x, lam, shape) for shape in shapes]
    return min(fits, key=lambda fit: fit.rmse)
