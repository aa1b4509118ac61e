"""Identification of the Table I model from a record (docs/control-core.md, "Model
identification"): b_i from the closed λ-loops (eq. 7), a and the arm and torque factors from
the discretised arm (eqs. 8, 9, 20-21), judged by the free-run θ on held-out rows.

Steps, on the first ``fit_fraction`` of the rows (the fit part):

1. b_i: the output-error first-order fit of each closed λ-loop (the gain tuning's, eq. 7);
   an invalid λ̂_i, and λ̂_i where r_λi = 0 (the eEMG's floor, no recruitment), is replaced
   by that loop model's prediction from r_λi.
2. a, Km/J, Rm/J, ks_i/J, θmax_i: the linear least squares of eq. (6) discretised as the arm
   is, with the terms beyond Table I (a constant torque, Coulomb friction, the co-contraction
   stiffness and damping, the fatigue of each torque factor) estimated beside them, and a by
   a bounded scalar search of the free-run simulation error (arm_fit).
3. Quality on the remaining rows: the arm simulated from the measured state at their start,
   driven by σ_i of eq. (8), against the measured θ (NRMSE); standard errors from the final
   fit's covariance; the verdict (quality).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from control_core.errors import ParameterError
from control_core.gain_tuning import FirstOrderLoopFit, identify_first_order_loop
from control_core.identification.arm_fit import (
    ARM_FIELDS,
    ArmFit,
    activation,
    fit_equation_error,
    simulate_angle,
)
from control_core.identification.quality import (
    MIN_EXCITATION,
    MIN_RECORD_S,
    Verdict,
    judge,
)
from control_core.identification.record import IdentificationRecord
from control_core.mechanics import make_arm
from control_core.parameters import PRESETS, PlantParameters
from control_core.plausible_ranges import PLANT_RANGES, calcium_pole_range, check_plausible_plant
from control_core.validation import within

PARAMETER_FIELDS = ("Km_J", "Rm_J", "theta_max1", "theta_max2", "ks1_J", "ks2_J", "a", "b1", "b2")
"""The identified fields, named as in a parameter file (control_core.parameters)."""

DEFAULT_FIT_FRACTION = 0.7

DEFAULT_ARM_MODEL = "continuous"

JUDGED_FIELDS = ("Km_J", "Rm_J", "a")
"""Estimates whose standard error the verdict judges, with the torque factors at rest
ks_i·θmax_i. ks_i and θmax_i one by one are reported but not judged: θmax_i lies far outside
the angles an excitation can safely reach, so only the change of f_i with θ over the visited
angles separates them, and that change is shared with the co-contraction stiffness; their
errors are large and correlated while the torque over the visited angles is sharp."""


@dataclass(frozen=True, slots=True)
class IdentificationQuality:
    """How well the identified model explains the record, and what to do with it."""

    verdict: Verdict
    reason: str
    nrmse: float | None
    """Free-run θ error on the held-out rows, RMS / standard deviation (None: not simulated)."""
    standard_errors: dict[str, float]
    """Per estimated field (b_i excluded: their quality is the loop fit's r²)."""
    loop_r_squared: dict[str, float]
    n_fit: int
    n_validation: int
    angle_range_rad: tuple[float, float] | None = None
    """The lowest and highest θ of the fit rows: the model is fitted on these angles only, and
    f_i beyond them is extrapolated (ks_i and θmax_i one by one are sharp only when it is wide)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict (a NaN or infinite number becomes None)."""

        def clean(value: float | None) -> float | None:
            return value if value is not None and math.isfinite(value) else None

        return {
            "verdict": self.verdict.value,
            "reason": self.reason,
            "nrmse": clean(self.nrmse),
            "standard_errors": {k: clean(v) for k, v in self.standard_errors.items()},
            "loop_r_squared": {k: clean(v) for k, v in self.loop_r_squared.items()},
            "n_fit": self.n_fit,
            "n_validation": self.n_validation,
            "angle_range_rad": None if self.angle_range_rad is None else list(self.angle_range_rad),
        }


@dataclass(frozen=True, slots=True)
class IdentificationResult:
    """The estimates, the plausible parameter set (None unless valid and plausible), the quality
    and the held-out traces (for the figure of measured against simulated θ)."""

    estimates: dict[str, float]
    parameters: PlantParameters | None
    quality: IdentificationQuality
    unmodelled: dict[str, float] = field(default_factory=dict)
    """The terms beyond Table I estimated beside it (arm_fit.UNMODELLED_FIELDS)."""
    validation_start: int = 0
    validation_theta: np.ndarray = field(default_factory=lambda: np.empty(0))
    validation_simulated: np.ndarray = field(default_factory=lambda: np.empty(0))

    def to_dict(self) -> dict[str, Any]:
        """The parameter-file fields (None where not estimated) plus ``quality`` and
        ``unmodelled``."""
        out: dict[str, Any] = {
            name: self.estimates[name]
            if math.isfinite(self.estimates.get(name, math.nan))
            else None
            for name in PARAMETER_FIELDS
        }
        out["quality"] = self.quality.to_dict()
        out["unmodelled"] = {
            name: value if math.isfinite(value) else None for name, value in self.unmodelled.items()
        }
        return out


def _redo(reason: str, n_fit: int, n_validation: int, **known: float) -> IdentificationResult:
    quality = IdentificationQuality(Verdict.REDO, reason, None, {}, {}, n_fit, n_validation)
    return IdentificationResult(dict(known), None, quality)


def _filled_recruitment(lambda_hat: np.ndarray, r: np.ndarray, b: float) -> np.ndarray:
    """λ̂ for the arm fit: each invalid row, and each row where no recruitment was demanded
    (r_λ = 0), replaced by the loop model λ(k+1) = b λ(k) + (1 − b) r(k).

    With r_λ = 0 the λ-loop stimulates below threshold, so the muscle recruits (almost)
    nothing and λ̂ there is the eEMG's floor: volitional EMG, noise, mains. Taken as recruitment,
    that floor is an activation that moves nothing, a bias of every arm estimate (raw eEMG of
    ``noisy_emg``: λ̂₁ 0.10 where the subject recruited 0.01; Rm/J +44 % with it, +11 %
    without it). On a clean eEMG the floor is near zero and the loop model agrees with λ̂.
    """
    out = np.where(r > 0.0, lambda_hat, math.nan).tolist()
    refs = r.tolist()
    if math.isnan(out[0]):
        out[0] = 0.0
    for k in range(1, len(out)):
        if math.isnan(out[k]):
            out[k] = b * out[k - 1] + (1.0 - b) * refs[k - 1]
    return np.asarray(out)


def identify_model(
    record: IdentificationRecord,
    *,
    fit_fraction: float = DEFAULT_FIT_FRACTION,
    arm_model: str = DEFAULT_ARM_MODEL,
) -> IdentificationResult:
    """Estimate the Table I parameters from ``record`` (module docstring); never raises for a
    poor record: the verdict is then ``redo`` with the reason.

    ``arm_model``: the arm the fit and the validation simulate, ``"continuous"`` (eq. 6
    solved exactly between samples: a subject's arm) or ``"euler"`` (eqs. 20-21: a record of the
    Euler nominal plant).
    """
    make_arm(arm_model, PRESETS["table-1b"].plant)  # an unknown model fails before any fit
    within("fit_fraction", fit_fraction, 0.0, 1.0, low_open=True, high_open=True)
    n = record.n_samples
    n_fit = round(fit_fraction * n)
    n_validation = n - n_fit
    duration = n * record.Ta
    if duration < MIN_RECORD_S:
        return _redo(
            f"the record is too short ({duration:.1f} s < {MIN_RECORD_S:g} s)", n_fit, n_validation
        )
    fit = slice(0, n_fit)
    loops: dict[str, FirstOrderLoopFit] = {}
    for muscle in (1, 2):
        r = record.reference(muscle)
        excitation = float(np.std(r[fit]))
        if excitation < MIN_EXCITATION:
            return _redo(
                f"muscle {muscle} was not excited (r_λ{muscle} standard deviation "
                f"{excitation:.3f} < {MIN_EXCITATION:g} in the fit part)",
                n_fit,
                n_validation,
            )
        try:
            loops[f"b{muscle}"] = identify_first_order_loop(r[fit], record.recruitment(muscle)[fit])
        except ParameterError as error:
            return _redo(
                f"the λ-loop of muscle {muscle} cannot be fitted: {error.reason}",
                n_fit,
                n_validation,
            )
    b = {name: loop.b for name, loop in loops.items()}
    recruitment = [
        _filled_recruitment(record.recruitment(m), record.reference(m), b[f"b{m}"]) for m in (1, 2)
    ]
    theta, theta_dot = record.theta, record.velocity()
    a_range = calcium_pole_range(record.Ta)
    theta_max_bounds = (
        (PLANT_RANGES["theta_max1"].low, PLANT_RANGES["theta_max1"].high),
        (PLANT_RANGES["theta_max2"].low, PLANT_RANGES["theta_max2"].high),
    )
    arm: ArmFit = fit_equation_error(
        theta[fit],
        theta_dot[fit],
        recruitment[0][fit],
        recruitment[1][fit],
        record.Ta,
        (a_range.low, a_range.high),
        arm_model,
        theta_max_bounds,
    )
    estimates = {name: arm.value(name) for name in ARM_FIELDS} | b
    errors = {name: arm.standard_error(name) for name in ARM_FIELDS}
    r_squared = {name: loop.r_squared for name, loop in loops.items()}
    angles = (float(np.min(theta[fit])), float(np.max(theta[fit])))
    try:
        plant = PlantParameters(**estimates, Ta=record.Ta)
        check_plausible_plant(plant, record.Ta)
    except ParameterError as error:
        quality = IdentificationQuality(
            Verdict.REDO,
            f"implausible estimate: {error}",
            None,
            errors,
            r_squared,
            n_fit,
            n_validation,
            angles,
        )
        return IdentificationResult(estimates, None, quality, arm.unmodelled)
    a = plant.a
    sigma1, sigma2 = (activation(lam, a) for lam in recruitment)
    before = (record.Ta * float(np.sum(sigma1[:n_fit])), record.Ta * float(np.sum(sigma2[:n_fit])))
    simulated = simulate_angle(
        arm.coefficients,
        record.Ta,
        float(theta[n_fit]),
        float(theta_dot[n_fit]),
        sigma1[n_fit:],
        sigma2[n_fit:],
        arm_model,
        before,
    )
    measured = theta[n_fit:]
    spread = float(np.std(measured))
    rms = float(np.sqrt(np.mean((simulated - measured) ** 2)))
    nrmse = rms / spread if spread > 0.0 else math.inf
    relative = {name: errors[name] / abs(estimates[name]) for name in JUDGED_FIELDS}
    for i in (1, 2):
        torque = abs(estimates[f"ks{i}_J"] * estimates[f"theta_max{i}"])
        torque_error = arm.product_standard_error(f"ks{i}_J", f"theta_max{i}")
        relative[f"ks{i}_J·theta_max{i}"] = torque_error / torque
    verdict, reason = judge(nrmse, relative, r_squared, arm.held)
    quality = IdentificationQuality(
        verdict, reason, nrmse, errors, r_squared, n_fit, n_validation, angles
    )
    return IdentificationResult(
        estimates, plant, quality, arm.unmodelled, n_fit, measured, simulated
    )
