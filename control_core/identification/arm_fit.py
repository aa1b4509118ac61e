"""The arm and torque factors (eqs. 20-21 with eq. 9) and the calcium pole a (eq. 8), fitted,
with the effects a subject has beyond eq. (6) estimated beside them so that they do not bias
the Table I values.

With the activations σ_i known, eq. (6) with T = σ₁f₁(θ) + σ₂f₂(θ) plus those effects,

    θ̈ = −(Km + k_cc T_cc) θ − (Rm + r_cc T_cc) θ̇ + T₁ + T₂ + d − F_c sgn θ̇,
    T_i = σ_i ks_i (θmax_i − θ) (1 − φ_i S_i),   T_cc = min(T₁, −T₂),

(per unit J) is linear in the coefficients (Km, Rm, ks₁, ks₁θmax₁, ks₂, ks₂θmax₂, d, F_c, k_cc,
r_cc, φ₁, φ₂) once T_cc and the torque factors in the φ_i terms are known, which a few passes
of the least squares supply (each pass takes them from the previous one). The terms beyond
Table I:

- d, a constant torque (a tilted plane, a gravity residual, a bias of the angle sensor);
- F_c, Coulomb friction; rows where the arm sticks (static friction: the equation does not
  hold there, the friction takes any value up to the breakaway torque) are left out;
- k_cc, r_cc, the growth of stiffness and damping with co-contraction T_cc;
- φ_i, the fall of each torque factor with the activation S_i(k) = Ta Σ_{j<k} σ_i(j)
  delivered since the record's start (fatigue; also an eEMG whose gain drifts from the force).
  Table I's torque factors are those at S_i = 0, the muscle as it was when the record began.

σ_i follows from the recruitment by eq. (8) once a is chosen, so a is found by a bounded
one-dimensional search of the free-run simulation error of θ (each trial solves the linear
problem and simulates the fitted arm), which the noise of θ̇ in the regressors does not bias.

The discretisation matches the arm: for the Euler arm (eqs. 20-21) the regressors are θ(k)
and θ̇(k); for a continuous arm, whose θ̇(k+1) − θ̇(k) is the integral of θ̈ over the sample
with σ_i held, the integral of θ̇ is exactly θ(k+1) − θ(k) and that of θ is the trapezoid
(θ(k) + θ(k+1))Ta/2. Forward Euler regressors on a continuous arm biased Km/J by −6 % and the
torque factors by −5 % on a noise-free subject; the integral form, by about 1 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_core.mechanics import oscillator_step

ARM_FIELDS = ("Km_J", "Rm_J", "ks1_J", "theta_max1", "ks2_J", "theta_max2", "a")
"""The Table I parameters this module estimates, in the order of :attr:`ArmFit.values`."""

UNMODELLED_FIELDS = (
    "torque_offset",
    "coulomb_friction",
    "co_contraction_stiffness",
    "co_contraction_damping",
    "fatigue1",
    "fatigue2",
)
"""The terms beyond Table I (module docstring), in the order of :attr:`ArmFit.unmodelled`:
d and F_c [rad/s²], k_cc [1/rad] and r_cc [s/rad] (per rad/s² of co-contraction), and per
muscle φ_i [1/s], the relative fall of its torque factor per second of full activation."""

_N_COEFFICIENTS = 12
"""(Km, Rm, ks₁, c₁, ks₂, c₂, d, F_c, k_cc, r_cc, φ₁, φ₂), c_i = ks_iθmax_i."""

REGRESSION_CUTOFF_HZ = 4.0
"""Corner of the zero-phase low-pass (2nd-order Butterworth, run forwards and backwards) applied
alike to the acceleration and to every regressor before the least squares. A linear filter
applied to both sides keeps the linear relation exact, and removes the noise that differencing
θ̇ amplifies; 4 Hz is well above the arm (about 0.3 Hz), the λ-loop and calcium corners (about
2 Hz) and below the Nyquist frequency of Ta = 36 ms (13.9 Hz)."""

FILTER_EDGE_SAMPLES = 10
"""Rows dropped at each end of the filtered regression (the filter's start-up transient)."""

STUCK_SPEED_RAD_S = 0.005
"""Below this low-passed speed the arm is taken to stick (static friction) and, with
:data:`STUCK_MARGIN_SAMPLES` either side (the filter spreads the stuck rows' error), the rows
are left out; it is also the dead-band of sgn θ̇. On the sticky virtual subject (breakaway
0.3 rad/s²) keeping those rows biased Km/J by −12 % and Rm/J by +9 %, leaving them out by
−6 % and +5 %."""

STUCK_MARGIN_SAMPLES = 6

CO_CONTRACTION_PASSES = 3
"""Least-squares passes after the first (T_cc from the previous pass); the third changed the
estimates by less than 0.1 % on the virtual subjects."""

_A_GRID_POINTS = 24
"""Coarse grid of a before the bounded refinement (the residual need not be unimodal)."""


@dataclass(frozen=True, slots=True)
class ArmFit:
    """Estimates of :data:`ARM_FIELDS`, their covariance, the fit's residual, and the full
    coefficient vector of the module docstring (what the simulation of the fit uses)."""

    values: tuple[float, ...]
    covariance: np.ndarray
    rmse: float
    """RMS of the equation error of the final least squares [rad/s²]."""
    coefficients: tuple[float, ...] = (0.0,) * _N_COEFFICIENTS
    held: tuple[str, ...] = ()
    """The θmax_i fields the fit held on a bound of their range (:func:`_bounded_fit`)."""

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

    @property
    def unmodelled(self) -> dict[str, float]:
        """The terms beyond Table I, by :data:`UNMODELLED_FIELDS` name."""
        return dict(zip(UNMODELLED_FIELDS, self.coefficients[6:], strict=True))


def activation(recruitment: np.ndarray, a: float) -> np.ndarray:
    """σ(k+1) = a σ(k) + (1 − a) λ(k) (eq. 8), from σ(0) = λ(0) (the record starts at rest or
    in a steady state)."""
    from scipy.signal import lfilter  # noqa: PLC0415 - scipy only when a fit runs

    start = float(recruitment[0])
    return start + lfilter([0.0, 1.0 - a], [1.0, -a], recruitment - start)


def delivered_activation(sigma: np.ndarray, Ta: float) -> np.ndarray:
    """S(k) = Ta Σ_{j<k} σ(j): the activation delivered before sample k (S(0) = 0)."""
    out = np.zeros_like(sigma)
    out[1:] = Ta * np.cumsum(sigma[:-1])
    return out


def _friction_sign(speed: float) -> float:
    if speed > STUCK_SPEED_RAD_S:
        return 1.0
    if speed < -STUCK_SPEED_RAD_S:
        return -1.0
    return 0.0


def simulate_angle(
    coefficients: tuple[float, ...],
    Ta: float,
    theta0: float,
    theta_dot0: float,
    sigma1: np.ndarray,
    sigma2: np.ndarray,
    arm_model: str,
    delivered_before: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Free-run θ of the fitted arm (the module docstring's equation with ``coefficients``)
    driven by σ_i, from the state (θ0, θ̇0) at row 0: row k is θ(k); ``delivered_before`` is
    S_i at row 0 (the activation delivered before it, for a simulation of a later part of the
    record). ``arm_model``
    ``"continuous"``: each sample solved exactly with σ_i, T_cc and sgn θ̇ held at the
    sample's start (control_core.mechanics.oscillator_step); ``"euler"``: eqs. (20)-(21)."""
    if arm_model not in ("euler", "continuous"):
        raise ValueError(f"arm model: expected 'euler' or 'continuous', got {arm_model!r}")
    km, rm, ks1, c1, ks2, c2, d, fc, kcc, rcc, phi1, phi2 = coefficients
    s1_delivered = (delivered_before[0] + delivered_activation(sigma1, Ta)).tolist()
    s2_delivered = (delivered_before[1] + delivered_activation(sigma2, Ta)).tolist()
    theta, theta_dot = theta0, theta_dot0
    out = np.empty(sigma1.size)
    for k, (s1, s2) in enumerate(zip(sigma1.tolist(), sigma2.tolist(), strict=True)):
        out[k] = theta
        fitness1 = s1 * (1.0 - phi1 * s1_delivered[k])
        fitness2 = s2 * (1.0 - phi2 * s2_delivered[k])
        stiffness1, force1 = fitness1 * ks1, fitness1 * c1
        stiffness2, force2 = fitness2 * ks2, fitness2 * c2
        tcc = max(0.0, min(force1 - stiffness1 * theta, stiffness2 * theta - force2))
        stiffness = km + kcc * tcc + stiffness1 + stiffness2
        damping = rm + rcc * tcc
        force = force1 + force2 + d - fc * _friction_sign(theta_dot)
        if arm_model == "euler":
            acc = force - stiffness * theta - damping * theta_dot
            theta, theta_dot = theta + Ta * theta_dot, theta_dot + Ta * acc
        else:
            theta, theta_dot = oscillator_step(theta, theta_dot, stiffness, damping, force, Ta)
    return out


def _simulation_error(
    coefficients: tuple[float, ...],
    a: float,
    theta: np.ndarray,
    theta_dot: np.ndarray,
    recruitment: tuple[np.ndarray, np.ndarray],
    Ta: float,
    arm_model: str,
) -> np.ndarray:
    """Free-run θ of the fitted arm (σ_i from the recruitment by eq. 8 with ``a``), started at
    the measured θ(0), θ̇(0), minus the measured θ."""
    sigma1, sigma2 = (activation(lam, a) for lam in recruitment)
    start = (float(theta[0]), float(theta_dot[0]))
    simulated = simulate_angle(coefficients, Ta, *start, sigma1, sigma2, arm_model)
    return simulated - theta


def _regression(
    theta: np.ndarray,
    theta_dot: np.ndarray,
    sigma1: np.ndarray,
    sigma2: np.ndarray,
    Ta: float,
    arm_model: str,
    previous: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The filtered target and regressors of the module docstring's linear problem, on the
    rows kept (edges and stuck rows left out). Without ``previous`` coefficients T_cc and the
    torque factors of the φ_i columns are unknown and those four columns are zero (the least
    squares then sets k_cc = r_cc = φ_i = 0)."""
    from scipy.signal import butter, filtfilt  # noqa: PLC0415

    if arm_model == "euler":
        x, v = theta[:-1], theta_dot[:-1]
    else:
        x, v = 0.5 * (theta[:-1] + theta[1:]), np.diff(theta) / Ta
    s1, s2 = sigma1[:-1], sigma2[:-1]
    d1, d2 = delivered_activation(sigma1, Ta)[:-1], delivered_activation(sigma2, Ta)[:-1]
    if previous is None:
        tcc = f1 = f2 = np.zeros_like(x)
    else:
        _, _, ks1, c1, ks2, c2, _, _, _, _, phi1, phi2 = previous
        f1 = s1 * (c1 - ks1 * x)
        f2 = s2 * (c2 - ks2 * x)
        tcc = np.minimum(
            np.maximum(f1 * (1.0 - phi1 * d1), 0.0), np.maximum(-f2 * (1.0 - phi2 * d2), 0.0)
        )
    b, a = butter(2, REGRESSION_CUTOFF_HZ, fs=1.0 / Ta)
    speed = filtfilt(b, a, v)
    sign = np.where(speed > STUCK_SPEED_RAD_S, 1.0, 0.0) - np.where(
        speed < -STUCK_SPEED_RAD_S, 1.0, 0.0
    )
    table_i = (-x, -v, -s1 * x, s1, -s2 * x, s2)
    beyond = (np.ones_like(x), -sign, -tcc * x, -tcc * v, -f1 * d1, -f2 * d2)
    regressors = np.column_stack([*table_i, *beyond])
    target = np.diff(theta_dot) / Ta
    stuck = np.abs(speed) < STUCK_SPEED_RAD_S
    width = 2 * STUCK_MARGIN_SAMPLES + 1
    near_stuck = np.convolve(stuck.astype(np.float64), np.ones(width), mode="same") > 0.0
    keep = ~near_stuck
    keep[:FILTER_EDGE_SAMPLES] = keep[-FILTER_EDGE_SAMPLES:] = False
    filtered_target = filtfilt(b, a, target)[keep]
    return filtered_target, filtfilt(b, a, regressors, axis=0)[keep]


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


_TORQUE_COLUMNS = ((2, 3), (4, 5))
"""Per muscle, the columns of ks_i and of c_i = ks_iθmax_i in the regression."""

_NON_NEGATIVE_COLUMNS = (7, 8, 9)
"""F_c, k_cc and r_cc: friction opposes motion, co-contraction stiffens and damps the joint."""


def _bounded_fit(
    target: np.ndarray,
    regressors: np.ndarray,
    theta_max_bounds: tuple[tuple[float, float], tuple[float, float]] | None,
) -> tuple[np.ndarray, np.ndarray, float, dict[str, float]]:
    """:func:`_linear_fit` under the physical constraints, by active sets: a coefficient of
    :data:`_NON_NEGATIVE_COLUMNS` that comes out negative is held at 0, and a muscle whose
    θmax_i = c_i/ks_i lies outside ``theta_max_bounds`` is fitted again with θmax_i at the
    nearer bound (its one torque column is then σ_i(θmax_i − θ)); repeated until nothing is
    violated. Only f_i near the visited angles is sharp (module docstring): a weak muscle's
    free θmax_i can land far beyond any joint's range while the torque it predicts there is
    right, and the record's noise can make k_cc, which shares its column's shape with the
    −ks_iσ_iθ terms, negative (−0.7 1/rad on a noisy record of a subject without it, ks₁
    then 10 % low). Also returns the θmax_i fields held on a bound, with the bound."""
    mapping = np.eye(regressors.shape[1])
    while True:
        free = [j for j in range(mapping.shape[0]) if mapping[:, j].any()]
        columns = mapping[:, free]
        q, q_covariance, cost = _linear_fit(target, regressors @ columns)
        p, covariance = columns @ q, columns @ q_covariance @ columns.T
        changed = False
        for j in _NON_NEGATIVE_COLUMNS:
            if p[j] < 0.0:
                mapping[j, j] = 0.0
                changed = True
        if theta_max_bounds is not None:
            for (ks_col, c_col), (low, high) in zip(_TORQUE_COLUMNS, theta_max_bounds, strict=True):
                if mapping[c_col, c_col] == 0.0:
                    continue  # already held on a bound
                ks, c = float(p[ks_col]), float(p[c_col])
                if ks > 0.0 and low <= c / ks <= high:
                    continue
                nearer_high = c / ks > high if ks > 0.0 else c > 0.0
                mapping[c_col, c_col] = 0.0
                mapping[c_col, ks_col] = high if nearer_high else low
                changed = True
        if not changed:
            held = {
                f"theta_max{i}": float(mapping[c_col, ks_col])
                for i, (ks_col, c_col) in enumerate(_TORQUE_COLUMNS, start=1)
                if mapping[c_col, c_col] == 0.0
            }
            return p, covariance, cost, held


def _to_table_form(
    p: np.ndarray, covariance: np.ndarray, a: float
) -> tuple[tuple[float, ...], np.ndarray]:
    """(Km, Rm, ks₁, ks₁θmax₁, ks₂, ks₂θmax₂, …) → :data:`ARM_FIELDS` order, θmax_i = c_i/ks_i,
    with the covariance carried over by the delta method (a: no variance here)."""
    km, rm, ks1, c1, ks2, c2 = (float(v) for v in p[:6])
    tiny = 1e-12
    t1 = c1 / ks1 if abs(ks1) > tiny else math.copysign(math.inf, c1)
    t2 = c2 / ks2 if abs(ks2) > tiny else math.copysign(math.inf, c2)
    jac = np.zeros((7, 6))
    jac[0, 0] = jac[1, 1] = jac[2, 2] = jac[4, 4] = 1.0
    if math.isfinite(t1):
        jac[3, 2], jac[3, 3] = -t1 / ks1, 1.0 / ks1
    if math.isfinite(t2):
        jac[5, 4], jac[5, 5] = -t2 / ks2, 1.0 / ks2
    return (km, rm, ks1, t1, ks2, t2, a), jac @ covariance[:6, :6] @ jac.T


def fit_equation_error(
    theta: np.ndarray,
    theta_dot: np.ndarray,
    recruitment1: np.ndarray,
    recruitment2: np.ndarray,
    Ta: float,
    a_bounds: tuple[float, float],
    arm_model: str = "continuous",
    theta_max_bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
) -> ArmFit:
    """The linear least squares of the module docstring (1 + :data:`CO_CONTRACTION_PASSES`
    passes; θmax_i within ``theta_max_bounds``, :func:`_bounded_fit`) for each trial a, and a
    by a bounded scalar search over ``a_bounds`` (a coarse grid, then the bounded Brent method
    around the best grid point) of the free-run simulation error of θ (:func:`simulate_angle`
    of the trial's coefficients). The equation error's own residual is a poor guide to a: on
    a stiff arm (Km/J 60) it put a at 0.53 for a true 0.68, and Km/J 27 % low; the simulation
    error put it at 0.68. a's standard error is that of a one-parameter output-error fit
    (the sensitivity of the simulated θ to a, the coefficients re-solved)."""
    from scipy.optimize import minimize_scalar  # noqa: PLC0415

    recruitment = (recruitment1, recruitment2)

    def solve(a: float) -> tuple[np.ndarray, np.ndarray, float, int, dict[str, float]]:
        sigma1, sigma2 = activation(recruitment1, a), activation(recruitment2, a)
        p: np.ndarray | None = None
        for _ in range(1 + CO_CONTRACTION_PASSES):
            target, regressors = _regression(theta, theta_dot, sigma1, sigma2, Ta, arm_model, p)
            p, covariance, cost, held = _bounded_fit(target, regressors, theta_max_bounds)
        assert p is not None  # at least one pass ran
        return p, covariance, cost, target.size, held

    def simulation_error(a: float) -> np.ndarray:
        coefficients = tuple(float(v) for v in solve(a)[0])
        return _simulation_error(coefficients, a, theta, theta_dot, recruitment, Ta, arm_model)

    def cost(a: float) -> float:
        error = simulation_error(a)
        return float(error @ error)

    grid = np.linspace(a_bounds[0], a_bounds[1], _A_GRID_POINTS)
    costs = [cost(float(a)) for a in grid]
    j = int(np.argmin(costs))
    lo = float(grid[max(j - 1, 0)])
    hi = float(grid[min(j + 1, grid.size - 1)])
    refined = minimize_scalar(cost, bounds=(lo, hi), method="bounded")
    a = float(refined.x) if refined.fun <= costs[j] else float(grid[j])
    p, covariance, rss, rows, held = solve(a)
    values, table_cov = _to_table_form(p, covariance, a)
    # A held θmax_i is its bound exactly (c_i/ks_i may round past it).
    values = tuple(held.get(name, value) for name, value in zip(ARM_FIELDS, values, strict=True))
    step = _A_SENSITIVITY_STEP
    sensitivity = (simulation_error(a + step) - simulation_error(a - step)) / (2.0 * step)
    table_cov[6, 6] = _covariance(sensitivity[:, np.newaxis], simulation_error(a))[0, 0]
    coefficients = tuple(float(v) for v in p)
    return ArmFit(values, table_cov, math.sqrt(rss / rows), coefficients, tuple(held))


_A_SENSITIVITY_STEP = 1e-3
"""Step of the central difference of the simulated θ with respect to a."""
