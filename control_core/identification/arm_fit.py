"""The arm and torque factors (eqs. 20-21 with eq. 9) and the calcium pole a (eq. 8), fitted.

With the activations σ_i known, eq. (21) with T = σ₁f₁(θ) + σ₂f₂(θ) is linear in the unknowns
p = (Km/J, Rm/J, ks₁/J, ks₁θmax₁/J, ks₂/J, ks₂θmax₂/J):

    (θ̇(k+1) − θ̇(k))/Ta = −Km θ − Rm θ̇ − ks₁ σ₁θ + ks₁θmax₁ σ₁ − ks₂ σ₂θ + ks₂θmax₂ σ₂

(all at sample k, per unit J), and σ_i follows from the recruitment by eq. (8) once a is chosen.
So a is found by a bounded one-dimensional search of the least-squares residual (each trial
solves the linear problem), then every parameter is refined on the free-run simulation error of
θ (output error), which the noise of θ̇ in the regressors does not bias.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_core.mechanics import make_arm
from control_core.parameters import PlantParameters

ARM_FIELDS = ("Km_J", "Rm_J", "ks1_J", "theta_max1", "ks2_J", "theta_max2", "a")
"""The parameters this module estimates, in the order of :attr:`ArmFit.values`."""

REGRESSION_CUTOFF_HZ = 4.0
"""Corner of the zero-phase low-pass (2nd-order Butterworth, run forwards and backwards) applied
alike to the acceleration and to every regressor before the least squares. A linear filter
applied to both sides keeps the linear relation exact, and removes the noise that differencing
θ̇ amplifies; 4 Hz is well above the arm (about 0.3 Hz), the λ-loop and calcium corners (about
2 Hz) and below the Nyquist frequency of Ta = 36 ms (13.9 Hz)."""

FILTER_EDGE_SAMPLES = 10
"""Rows dropped at each end of the filtered regression (the filter's start-up transient)."""

_A_GRID_POINTS = 24
"""Coarse grid of a before the bounded refinement (the residual need not be unimodal)."""


@dataclass(frozen=True, slots=True)
class ArmFit:
    """Estimates of :data:`ARM_FIELDS`, their covariance and the fit's residual."""

    values: tuple[float, ...]
    covariance: np.ndarray
    rmse: float
    """RMS of the residual the fit minimised (rad/s² equation error or rad output error)."""

    def value(self, name: str) -> float:
        return self.values[ARM_FIELDS.index(name)]

    def standard_error(self, name: str) -> float:
        i = ARM_FIELDS.index(name)
        return math.sqrt(max(float(self.covariance[i, i]), 0.0))

    def product_standard_error(self, first: str, second: str) -> float:
        """Standard error of value(first)·value(second), by the delta method."""
        i, j = ARM_FIELDS.index(first), ARM_FIELDS.index(second)
        gradient = np.zeros(len(ARM_FIELDS))
        gradient[i] += self.values[j]
        gradient[j] += self.values[i]
        return math.sqrt(max(float(gradient @ self.covariance @ gradient), 0.0))


def activation(recruitment: np.ndarray, a: float) -> np.ndarray:
    """σ(k+1) = a σ(k) + (1 − a) λ(k) (eq. 8), from σ(0) = λ(0) (the record starts at rest or
    in a steady state)."""
    from scipy.signal import lfilter  # noqa: PLC0415 - scipy only when a fit runs

    start = float(recruitment[0])
    return start + lfilter([0.0, 1.0 - a], [1.0, -a], recruitment - start)


def arm_parameters(values: tuple[float, ...] | np.ndarray, Ta: float) -> PlantParameters:
    """A plant with the arm and torque values of :data:`ARM_FIELDS` (b_i play no part in the
    arm and are set to 0 here). Raises a ParameterError naming an invalid field."""
    named = dict(zip(ARM_FIELDS, (float(v) for v in values), strict=True))
    return PlantParameters(**named, b1=0.0, b2=0.0, Ta=Ta)


def simulate_angle(
    plant: PlantParameters,
    theta0: float,
    theta_dot0: float,
    sigma1: np.ndarray,
    sigma2: np.ndarray,
    arm_model: str,
) -> np.ndarray:
    """Free-run θ of the arm ``arm_model`` (``"euler"``, eqs. 20-21, or ``"continuous"``, eq. 6:
    control_core.mechanics) driven by σ_i, from the state (θ0, θ̇0) at row 0: row k is θ(k)."""
    arm = make_arm(arm_model, plant)
    arm.theta, arm.theta_dot = theta0, theta_dot0
    out = np.empty(sigma1.size)
    for k, (s1, s2) in enumerate(zip(sigma1.tolist(), sigma2.tolist(), strict=True)):
        out[k] = arm.theta
        arm.step(s1, s2)
    return out


def _regression(
    theta: np.ndarray, theta_dot: np.ndarray, sigma1: np.ndarray, sigma2: np.ndarray, Ta: float
) -> tuple[np.ndarray, np.ndarray]:
    """The filtered target and regressors of the module docstring's linear problem."""
    from scipy.signal import butter, filtfilt  # noqa: PLC0415

    x1, x2, s1, s2 = theta[:-1], theta_dot[:-1], sigma1[:-1], sigma2[:-1]
    target = np.diff(theta_dot) / Ta
    regressors = np.column_stack((-x1, -x2, -s1 * x1, s1, -s2 * x1, s2))
    b, a = butter(2, REGRESSION_CUTOFF_HZ, fs=1.0 / Ta)
    keep = slice(FILTER_EDGE_SAMPLES, -FILTER_EDGE_SAMPLES)
    return filtfilt(b, a, target)[keep], filtfilt(b, a, regressors, axis=0)[keep]


def correlation_inflation(residual: np.ndarray) -> float:
    """1 + 2 Σ ρ_k, the integrated autocorrelation of ``residual`` (summed while ρ_k > 0).

    s²(JᵀJ)⁻¹ assumes white residuals; the filtered equation error and the output error (which
    carries the arm's response to the λ̂ noise) are coloured, and n correlated residuals carry
    the information of about n / (1 + 2 Σ ρ_k) independent ones. The covariance is scaled by
    this factor so that the standard errors are not optimistic.
    """
    centred = residual - residual.mean()
    n = centred.size
    spectrum = np.fft.rfft(centred, 2 * n)
    autocovariance = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
    if autocovariance[0] <= 0.0:
        return 1.0
    rho = autocovariance[1 : n // 10] / autocovariance[0]
    negative = np.flatnonzero(rho <= 0.0)
    positive_lags = rho[: negative[0]] if negative.size else rho
    return max(1.0, 1.0 + 2.0 * float(positive_lags.sum()))


def _covariance(jacobian: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """s²(JᵀJ)⁻¹ scaled by :func:`correlation_inflation`."""
    dof = max(residual.size - jacobian.shape[1], 1)
    s_squared = float(residual @ residual) / dof
    inflation = correlation_inflation(residual)
    return inflation * s_squared * np.linalg.pinv(jacobian.T @ jacobian)


def _linear_fit(target: np.ndarray, regressors: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares p, its covariance (:func:`_covariance`) and the residual sum of squares."""
    p, *_ = np.linalg.lstsq(regressors, target, rcond=None)
    residual = target - regressors @ p
    return p, _covariance(regressors, residual), float(residual @ residual)


def _to_table_form(
    p: np.ndarray, covariance: np.ndarray, a: float
) -> tuple[tuple[float, ...], np.ndarray]:
    """(Km, Rm, ks₁, ks₁θmax₁, ks₂, ks₂θmax₂) → :data:`ARM_FIELDS` order, θmax_i = c_i/ks_i,
    with the covariance carried over by the delta method (a: no variance here)."""
    km, rm, ks1, c1, ks2, c2 = (float(v) for v in p)
    tiny = 1e-12
    t1 = c1 / ks1 if abs(ks1) > tiny else math.copysign(math.inf, c1)
    t2 = c2 / ks2 if abs(ks2) > tiny else math.copysign(math.inf, c2)
    jac = np.zeros((7, 6))
    jac[0, 0] = jac[1, 1] = jac[2, 2] = jac[4, 4] = 1.0
    if math.isfinite(t1):
        jac[3, 2], jac[3, 3] = -t1 / ks1, 1.0 / ks1
    if math.isfinite(t2):
        jac[5, 4], jac[5, 5] = -t2 / ks2, 1.0 / ks2
    return (km, rm, ks1, t1, ks2, t2, a), jac @ covariance @ jac.T


def fit_equation_error(
    theta: np.ndarray,
    theta_dot: np.ndarray,
    recruitment1: np.ndarray,
    recruitment2: np.ndarray,
    Ta: float,
    a_bounds: tuple[float, float],
) -> ArmFit:
    """The linear least squares of the module docstring, with a by a bounded scalar search of
    its residual over ``a_bounds`` (a coarse grid, then the bounded Brent method around the
    best grid point)."""
    from scipy.optimize import minimize_scalar  # noqa: PLC0415

    def rss(a: float) -> float:
        target, regressors = _regression(
            theta, theta_dot, activation(recruitment1, a), activation(recruitment2, a), Ta
        )
        p, *_ = np.linalg.lstsq(regressors, target, rcond=None)
        residual = target - regressors @ p
        return float(residual @ residual)

    grid = np.linspace(a_bounds[0], a_bounds[1], _A_GRID_POINTS)
    costs = [rss(float(a)) for a in grid]
    j = int(np.argmin(costs))
    lo = float(grid[max(j - 1, 0)])
    hi = float(grid[min(j + 1, grid.size - 1)])
    refined = minimize_scalar(rss, bounds=(lo, hi), method="bounded")
    a = float(refined.x) if refined.fun <= costs[j] else float(grid[j])
    target, regressors = _regression(
        theta, theta_dot, activation(recruitment1, a), activation(recruitment2, a), Ta
    )
    p, covariance, cost = _linear_fit(target, regressors)
    values, table_cov = _to_table_form(p, covariance, a)
    return ArmFit(values, table_cov, math.sqrt(cost / target.size))


_VALUE_BOUNDS = (
    (1e-6, 1e-6, 1e-6, 1e-3, 1e-6, -10.0 * math.pi, 0.0),
    (np.inf, np.inf, np.inf, 10.0 * math.pi, np.inf, -1e-3, 1.0 - 1e-6),
)
"""Where the refinement may search: the domain of PlantParameters (positive gains, θmax₁ > 0 >
θmax₂, 0 ≤ a < 1), far wider than the plausible ranges (which judge the result, not bound it)."""


def refine_output_error(
    start: ArmFit,
    theta: np.ndarray,
    theta_dot: np.ndarray,
    recruitment1: np.ndarray,
    recruitment2: np.ndarray,
    Ta: float,
    arm_model: str,
) -> ArmFit:
    """Nonlinear least squares (scipy's trust-region reflective method) of the free-run θ error
    (:func:`simulate_angle` of ``arm_model``, started at the measured θ(0), θ̇(0)) over every
    :data:`ARM_FIELDS` value, from ``start``. The continuous arm removes the bias the Euler
    regression has on a record of a real (continuous-time) arm. The covariance is that of
    :func:`_covariance` at the optimum. Returns ``start`` when the refinement does not lower the
    simulation error (or ``start`` lies outside the domain)."""
    from scipy.optimize import least_squares  # noqa: PLC0415

    low, high = (np.asarray(b, dtype=np.float64) for b in _VALUE_BOUNDS)
    x0 = np.asarray(start.values, dtype=np.float64)
    if not (np.all(np.isfinite(x0)) and np.all(x0 > low) and np.all(x0 < high)):
        return start

    def residual(x: np.ndarray) -> np.ndarray:
        a = float(x[6])
        plant = arm_parameters(x, Ta)
        sim = simulate_angle(
            plant,
            float(theta[0]),
            float(theta_dot[0]),
            activation(recruitment1, a),
            activation(recruitment2, a),
            arm_model,
        )
        return sim - theta

    r0 = residual(x0)
    solution = least_squares(residual, x0, bounds=(low, high), x_scale="jac", max_nfev=60)
    if not solution.cost * 2.0 < float(r0 @ r0):
        return start
    covariance = _covariance(solution.jac, solution.fun)
    return ArmFit(
        tuple(float(v) for v in solution.x), covariance, math.sqrt(2.0 * solution.cost / theta.size)
    )
