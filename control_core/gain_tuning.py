"""λ-gain design and iterative tuning (Klauer's ``EC_LambdaFB_AutoCal``), pure per tick Ta.

:func:`design_gain_from_curve` places the closed-loop pole on the estimated recruitment curve's
slope, kg = (1 − p)/rc′(v_op); optionally :class:`LambdaGainTuning` refines kg iteratively:
closed-loop square-wave step tests, identification of the λ-loop as
λ̂(k+1) = b λ̂(k) + (1 − b) r_λ(k) (the paper, eq. (7)), and the update kg ← kg (1 − p)/(1 − b)
until b matches the target pole p. The stepping contract, the output and the failure record are
those of :mod:`control_core.calibration`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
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
from control_core.lambda_control import (
    DEFAULT_V_MAX,
    DEFAULT_V_MIN,
    STABILITY_LIMIT_LOOP_GAIN,
    LambdaController,
    LambdaControllerParams,
    design_lambda_gain,
)
from control_core.recruitment import RecruitmentCurve
from control_core.signals import SAMPLE_PERIOD_S
from control_core.validation import finite, fraction, from_mapping, integer_at_least


@dataclass(frozen=True, slots=True)
class LambdaGainDesign:
    """Pole placement kg = (1 − p)/g on a recruitment curve."""

    gain: float
    pole: float
    time_constant_s: float
    slope: float
    """g used for the design (λ units per unit v)."""
    v_operating: float
    lambda_operating: float
    robust: bool
    """True: g is the curve's maximum slope, so p is the fastest pole anywhere on the curve."""
    max_loop_gain: float
    """kg · max rc′: the loop is stable on the whole curve when this is < 2."""
    curve: RecruitmentCurve

    @property
    def stable_everywhere(self) -> bool:
        return self.max_loop_gain < STABILITY_LIMIT_LOOP_GAIN

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["curve"] = self.curve.to_dict()
        out["stable_everywhere"] = self.stable_everywhere
        return out


def design_gain_from_curve(
    curve: RecruitmentCurve,
    *,
    lambda_operating: float = 0.5,
    pole: float | None = None,
    time_constant_s: float | None = None,
    period_s: float = SAMPLE_PERIOD_S,
    robust: bool = False,
) -> LambdaGainDesign:
    """kg = (1 − p)/rc′(v_op) with v_op = rc⁻¹(λ_op).

    ``robust=True`` designs on max rc′ instead ("design for g_max"): the designed pole is then
    the fastest anywhere and the loop is slower, never unstable, elsewhere.
    """
    lam = finite("lambda_operating", lambda_operating)
    if not 0.0 < lam < curve.lambda_max:
        raise ParameterError(
            "lambda_operating", f"must lie strictly within 0 … {curve.lambda_max:g}, got {lam:g}"
        )
    v_op = curve.inverse(lam)
    slope = curve.max_slope if robust else curve.slope(v_op)
    gain = design_lambda_gain(slope, pole=pole, time_constant_s=time_constant_s, period_s=period_s)
    p = 1.0 - gain * slope
    return LambdaGainDesign(
        gain=gain,
        pole=p,
        time_constant_s=-period_s / math.log(p) if p > 0.0 else 0.0,
        slope=slope,
        v_operating=v_op,
        lambda_operating=lam,
        robust=robust,
        max_loop_gain=gain * curve.max_slope,
        curve=curve,
    )


@dataclass(frozen=True, slots=True)
class FirstOrderLoopFit:
    """λ̂(k+1) = b λ̂(k) + (1 − b) r(k) fitted to a closed-loop record (paper eq. 7)."""

    b: float
    initial_state: float
    rmse: float
    r_squared: float
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict."""
        return asdict(self)


_B_GRID = np.linspace(-0.995, 0.995, 400)
"""Coarse grid for the pole before the bounded refinement (the cost may be flat near b = 1).
Negative poles are included so that an over-tuned, ringing loop (kg·g > 1) is identified too."""

_B_MAX = 0.9999
"""Largest identifiable pole: b = 1 is a loop that does not respond."""


def identify_first_order_loop(
    r_lambda: np.ndarray, lambda_hat: np.ndarray, valid: np.ndarray | None = None
) -> FirstOrderLoopFit:
    """Output-error fit of b (and the initial state) of λ̂(k+1) = b λ̂(k) + (1 − b) r(k).

    Output error rather than equation error: λ̂ is noisy and appears as the regressor of an
    equation-error fit, which biases b towards 0 by about σ²/var(λ̂ − r). For fixed b the model
    output is ŷ(k) = bᵏ x0 + z_b(k) (z_b: response to r from rest), linear in x0, so x0 is solved
    in closed form and b found by a grid search refined with a bounded scalar minimisation.
    """
    r = np.asarray(r_lambda, dtype=np.float64).ravel()
    y = np.asarray(lambda_hat, dtype=np.float64).ravel()
    mask = np.isfinite(y) if valid is None else np.asarray(valid, dtype=bool) & np.isfinite(y)
    if r.shape != y.shape or mask.shape != y.shape:
        raise ParameterError("lambda_hat", "r_lambda, lambda_hat and valid need equal lengths")
    if np.count_nonzero(mask) < 3:
        raise ParameterError("lambda_hat", "needs at least 3 valid samples")
    from scipy.optimize import minimize_scalar  # noqa: PLC0415 - scipy only when a fit runs
    from scipy.signal import lfilter  # noqa: PLC0415

    k = np.arange(y.size)
    y_valid = np.where(mask, y, 0.0)

    def solve(b: float) -> tuple[float, float]:
        z = lfilter([0.0, 1.0 - b], [1.0, -b], r)
        basis = np.where(mask, b**k, 0.0)
        denom = float(basis @ basis)
        x0 = float(basis @ (y_valid - z) / denom) if denom > 0.0 else 0.0
        res = np.where(mask, y - (z + x0 * basis), 0.0)
        return float(res @ res), x0

    costs = [solve(float(b))[0] for b in _B_GRID]
    j = int(np.argmin(costs))
    lo = -_B_MAX if j == 0 else float(_B_GRID[j - 1])
    hi = _B_MAX if j + 1 >= _B_GRID.size else float(_B_GRID[j + 1])
    refined = minimize_scalar(lambda b: solve(b)[0], bounds=(lo, hi), method="bounded")
    b = float(refined.x) if refined.fun <= costs[j] else float(_B_GRID[j])
    cost, x0 = solve(b)
    n = int(np.count_nonzero(mask))
    ss_tot = float(np.sum((y[mask] - np.mean(y[mask])) ** 2))
    return FirstOrderLoopFit(
        b=b,
        initial_state=x0,
        rmse=math.sqrt(cost / n),
        r_squared=1.0 - cost / ss_tot if ss_tot > 0.0 else 0.0,
        n_samples=n,
    )


MAX_GAIN_CHANGE_FACTOR = 3.0
"""Per-iteration limit on kg_new/kg: one noisy identification must not throw the gain far."""


@dataclass(frozen=True, slots=True)
class LambdaGainTuningParams:
    """Iterative closed-loop tuning of kg (``EC_LambdaFB_AutoCal``).

    Per iteration a square-wave reference L_low, L_high, L_low, L_high, L_low, ``ticks_per_level``
    each; the loop is identified over the middle three levels (Klauer's evaluation window).
    λ units are those of λ̂ as fed to :meth:`LambdaGainTuning.step` (normalised by default).
    """

    initial_gain: float
    """kg of the first iteration, e.g. from :func:`design_gain_from_curve`."""
    target_pole: float
    lambda_low: float = 0.3
    lambda_high: float = 0.6
    ticks_per_level: int = KLAUER_TICKS_PER_SECOND
    max_iterations: int = 6
    pole_tolerance: float = 0.03
    """Converged when |b − target_pole| ≤ this."""
    gain_max: float = 5.0
    """Upper bound on kg (v per λ unit); a loop needing more has too small a slope."""
    v_min: float = DEFAULT_V_MIN
    v_max: float = DEFAULT_V_MAX
    v0: float | None = None
    """Initial v of the controller (bumpless start); None = v_min."""
    min_r_squared: float = 0.8
    max_invalid_fraction: float = 0.1
    max_saturated_fraction: float = 0.2
    """Abort when the controller sits at v_min or v_max for more of the window than this."""

    LEVELS = 5
    """Levels per iteration (Klauer: 5 levels, evaluation over the middle 3)."""

    def __post_init__(self) -> None:
        gain = finite("initial_gain", self.initial_gain)
        if gain <= 0.0:
            raise ParameterError("initial_gain", f"must be positive, got {gain:g}")
        pole = finite("target_pole", self.target_pole)
        if not 0.0 <= pole < 1.0:
            raise ParameterError("target_pole", f"needs 0 <= target_pole < 1, got {pole:g}")
        low = finite("lambda_low", self.lambda_low)
        high = finite("lambda_high", self.lambda_high)
        if high <= low:
            raise ParameterError("lambda_high", f"must exceed lambda_low ({low:g})")
        integer_at_least("ticks_per_level", self.ticks_per_level, 4)
        integer_at_least("max_iterations", self.max_iterations, 1)
        tol = finite("pole_tolerance", self.pole_tolerance)
        if not 0.0 < tol < 1.0:
            raise ParameterError("pole_tolerance", f"needs 0 < pole_tolerance < 1, got {tol:g}")
        if finite("gain_max", self.gain_max) < gain:
            raise ParameterError("gain_max", f"must be at least initial_gain ({gain:g})")
        # The controller parameters validate v_min/v_max with the same rules.
        LambdaControllerParams(gain, self.v_min, self.v_max)
        if self.v0 is not None:
            finite("v0", self.v0)
        fraction("min_r_squared", self.min_r_squared)
        fraction("max_invalid_fraction", self.max_invalid_fraction)
        fraction("max_saturated_fraction", self.max_saturated_fraction)

    @property
    def ticks_per_iteration(self) -> int:
        return self.LEVELS * self.ticks_per_level

    def reference(self, n: int) -> float:
        """r_λ at tick n of an iteration."""
        return self.lambda_high if (n // self.ticks_per_level) % 2 else self.lambda_low

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict; inverse of :meth:`from_dict`."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LambdaGainTuningParams:
        """Build from a dict; an unknown field is a ParameterError."""
        return from_mapping(cls, data)


@dataclass(frozen=True, slots=True)
class TuningIteration:
    """One closed-loop step test: the gain used, the identified loop and the raw data."""

    gain: float
    fit: FirstOrderLoopFit
    tracking_rms: float
    """Klauer's criterion sqrt(mean((r_λ − λ̂)²)) over the evaluation window."""
    r_lambda: tuple[float, ...]
    lambda_hat: tuple[float | None, ...]
    v: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict."""
        return {
            "gain": self.gain,
            "fit": self.fit.to_dict(),
            "tracking_rms": self.tracking_rms,
            "r_lambda": list(self.r_lambda),
            "lambda_hat": list(self.lambda_hat),
            "v": list(self.v),
        }


@dataclass(frozen=True, slots=True)
class LambdaGainTuningResult:
    """The tuned gain, the loop pole it achieved, and every iteration's data."""

    gain: float
    """kg of the converged iteration."""
    identified_pole: float
    """b identified with that gain."""
    target_pole: float
    iterations: tuple[TuningIteration, ...]
    params: LambdaGainTuningParams

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict."""
        return {
            "gain": self.gain,
            "identified_pole": self.identified_pole,
            "target_pole": self.target_pole,
            "iterations": [it.to_dict() for it in self.iterations],
            "params": self.params.to_dict(),
        }


class LambdaGainTuning:
    """State machine of the iterative λ-gain tuning (module docstring).

    State: a :class:`~control_core.lambda_control.LambdaController` running with the current kg,
    the tick counter within the iteration and the iterations so far. Each tick it takes λ̂(k)
    and outputs r_λ(k) and v(k) = controller(r_λ(k), λ̂(k)). After each iteration it identifies b
    and updates kg ← kg (1 − p)/(1 − b): with g_eff = (1 − b)/kg the loop's effective slope,
    (1 − p)/g_eff is the pole-placement gain.
    """

    PROCEDURE = "lambda_gain_tuning"

    def __init__(self, params: LambdaGainTuningParams, *, defer_fit: bool = False) -> None:
        """``defer_fit``: hand each iteration's identification out as a fit request (module
        docstring) instead of computing it inside the step."""
        self._params = params
        self._defer_fit = defer_fit
        self._gain = params.initial_gain
        self._controller = LambdaController(
            LambdaControllerParams(params.initial_gain, params.v_min, params.v_max), params.v0
        )
        self._n = 0
        self._r: list[float] = []
        self._y: list[float | None] = []
        self._v: list[float] = []
        self._at_bound: list[bool] = []
        self._iterations: list[TuningIteration] = []
        self._request: FitRequest | None = None
        self._tracking = math.nan
        self._final: CalibrationOutput | None = None

    @property
    def params(self) -> LambdaGainTuningParams:
        return self._params

    def step(self, lambda_hat: float | None, valid: bool = True) -> CalibrationOutput:
        """One tick: λ̂(k) in; r_λ(k) and v(k) out (v held while the iteration is fitted)."""
        if self._final is not None:
            return self._final
        p = self._params
        if self._n == p.ticks_per_iteration:
            request = None
            if self._request is None:
                self._final, request = self._end_iteration()
                if request is not None and not self._defer_fit:
                    self.complete(request, request.run())
                    request = None
                if self._final is not None:
                    return self._final
            if self._request is not None:
                return CalibrationOutput(
                    v=self._v[-1],
                    phase=Phase.FITTING.value,
                    done=False,
                    gain=self._gain,
                    iteration=len(self._iterations),
                    fit_request=request,
                    waiting=True,
                )
        y = measured(lambda_hat, valid)
        r = p.reference(self._n)
        out = self._controller.step(r, y, y is not None)
        self._r.append(r)
        self._y.append(y)
        self._v.append(out.v)
        self._at_bound.append(out.v in (p.v_min, p.v_max))
        self._n += 1
        return CalibrationOutput(
            v=out.v,
            phase=Phase.STEP_TEST.value,
            done=False,
            r_lambda=r,
            gain=self._gain,
            iteration=len(self._iterations),
        )

    def _end_iteration(self) -> tuple[CalibrationOutput | None, FitRequest | None]:
        """Check the finished iteration: the final output if it fails, else the request to
        identify its closed λ-loop."""
        p = self._params
        start = p.ticks_per_level
        stop = (p.LEVELS - 1) * p.ticks_per_level
        window = slice(start, stop + 1)  # λ̂(stop) closes the response to the last window tick
        r = np.asarray(self._r[window])
        y = np.array([np.nan if v is None else v for v in self._y[window]])
        valid = np.isfinite(y)
        at_bound = np.asarray(self._at_bound[window])
        self._tracking = (
            float(np.sqrt(np.mean((r[valid] - y[valid]) ** 2))) if valid.any() else math.nan
        )
        if 1.0 - np.mean(valid) > p.max_invalid_fraction:
            failed = f"{100 * (1 - np.mean(valid)):.0f} % of λ̂ invalid in step test"
            return self._abort(failed), None
        if np.mean(at_bound) > p.max_saturated_fraction:
            return self._abort(
                f"the controller sat at v_min or v_max for {100 * np.mean(at_bound):.0f} % of "
                "the step test: the λ levels are not reachable; move lambda_low/lambda_high "
                "into the calibrated range"
            ), None
        self._request = FitRequest(self.PROCEDURE, identify_first_order_loop, (r, y, valid))
        return None, self._request

    def complete(self, request: FitRequest, fit: FirstOrderLoopFit) -> None:
        """The identification of the last iteration: the next step ends the tuning or runs
        the next iteration with the updated gain."""
        if request is not self._request or self._final is not None:
            raise ValueError("not the fit request this tuning waits for")
        self._request = None
        self._final = self._after_fit(fit)

    def _after_fit(self, fit: FirstOrderLoopFit) -> CalibrationOutput | None:
        """Judge the identified iteration; the final output, or None to run another."""
        p = self._params
        iteration_no = len(self._iterations)
        tracking = self._tracking
        self._iterations.append(
            TuningIteration(
                gain=self._gain,
                fit=fit,
                tracking_rms=tracking,
                r_lambda=tuple(self._r),
                lambda_hat=tuple(self._y),
                v=tuple(self._v),
            )
        )
        # A ringing loop (b < 0) amplifies the λ̂ noise and fits poorly, but the sign of its
        # pole is clear and the remedy is known: reduce kg. Only a slow, poor fit is rejected.
        if fit.r_squared < p.min_r_squared and fit.b >= 0.0:
            return self._abort(
                f"the closed λ-loop is not first order (r² = {fit.r_squared:.2f} < "
                f"{p.min_r_squared:g}) in iteration {iteration_no}: noisy λ̂ or moving arm?"
            )
        if abs(fit.b - p.target_pole) <= p.pole_tolerance:
            result = LambdaGainTuningResult(
                gain=self._gain,
                identified_pole=fit.b,
                target_pole=p.target_pole,
                iterations=tuple(self._iterations),
                params=p,
            )
            return CalibrationOutput(
                v=STIMULATION_OFF,
                phase=Phase.DONE.value,
                done=True,
                gain=self._gain,
                iteration=iteration_no,
                result=result,
            )
        if len(self._iterations) >= p.max_iterations:
            return self._abort(
                f"no convergence in {p.max_iterations} iterations (last pole {fit.b:.3f}, "
                f"target {p.target_pole:.3f})"
            )
        factor = (1.0 - p.target_pole) / max(1.0 - fit.b, 1.0 - _B_MAX)
        factor = min(max(factor, 1.0 / MAX_GAIN_CHANGE_FACTOR), MAX_GAIN_CHANGE_FACTOR)
        new_gain = self._gain * factor
        if new_gain > p.gain_max:
            if self._gain >= p.gain_max:
                return self._abort(
                    f"gain limit {p.gain_max:g} reached with pole {fit.b:.3f} > target "
                    f"{p.target_pole:.3f}: the recruitment slope is too small here"
                )
            new_gain = p.gain_max
        self._gain = new_gain
        self._controller.set_params(LambdaControllerParams(new_gain, p.v_min, p.v_max))
        self._n = 0
        self._r, self._y, self._v, self._at_bound = [], [], [], []
        return None

    def _abort(self, reason: str) -> CalibrationOutput:
        failure = CalibrationFailure(
            procedure=self.PROCEDURE,
            phase=Phase.STEP_TEST.value,
            reason=reason,
            data={
                "iterations": [it.to_dict() for it in self._iterations],
                "r_lambda": list(self._r),
                "lambda_hat": list(self._y),
                "v": list(self._v),
                "params": self._params.to_dict(),
            },
        )
        return CalibrationOutput(
            v=STIMULATION_OFF,
            phase=Phase.ABORTED.value,
            done=True,
            gain=self._gain,
            iteration=len(self._iterations),
            failure=failure,
        )
