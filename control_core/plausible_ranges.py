"""Physiologically plausible values of an identified model and of a λ-calibration.

The dataclasses of :mod:`control_core.parameters`, :mod:`control_core.recruitment` and
:mod:`control_core.lambda_control` accept every value their equations can compute with. A value
a station stores for a subject must also be one an arm can have: this module holds those
bounds as data, each with its reason (docs/physiological-bounds.md), and the one check that the
API, the CLI and every identification use. Each refusal is a ParameterError naming the field
and the allowed range.

Model (Table I of the paper): the per-inertia gains Km/J, Rm/J, ks_i/J lie within one decade
below the smaller and above the larger of Table I(a) and I(b); the angles θmax_i within half a
turn of rest; the calcium pole a and the λ-loop poles b_i correspond to time constants of
muscle activation and of a useful λ-loop; Ta is the station's period. Calibration: λ values in
the range of normalised eEMG, a gain that keeps the λ-loop's pole 1 − kg·rc′ inside the unit
circle on the whole recruitment curve (control_core.lambda_control).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from control_core.errors import ParameterError
from control_core.lambda_control import STABILITY_LIMIT_LOOP_GAIN, LambdaControllerParams
from control_core.lambda_range_calibration import DEFAULT_MIN_RESPONSE_SNR
from control_core.parameters import PRESETS, ParameterSet, PlantParameters
from control_core.recruitment import RecruitmentCurve
from control_core.signals import SAMPLE_PERIOD_S
from control_core.validation import finite


@dataclass(frozen=True, slots=True)
class PlausibleRange:
    """The closed range low … high of one value, its unit and why (one line of the docs)."""

    low: float
    high: float
    unit: str
    reason: str

    def check(self, field: str, value: object) -> float:
        """``value`` as a float if it lies in the range, else a ParameterError naming ``field``."""
        out = finite(field, value)
        if not self.low <= out <= self.high:
            unit = f" {self.unit}" if self.unit else ""
            raise ParameterError(
                field,
                f"must lie within {self.low:.4g} … {self.high:.4g}{unit} ({self.reason}), "
                f"got {out:g}",
            )
        return out


TABLE_I = (PRESETS["table-1a"].plant, PRESETS["table-1b"].plant)
"""The two parameter sets of the paper's Table I: the simulation study and the healthy subject."""

GAIN_MARGIN_FACTOR = 10.0
"""Per-inertia gains may lie one decade beyond Table I either way: they scale with the arm's
inertia, its passive tissue and the stimulated muscle's strength, each of which varies
several-fold between subjects (docs/physiological-bounds.md)."""


def _table_span(*names: str, unit: str, reason: str) -> PlausibleRange:
    """One decade below the smallest and above the largest Table I value of ``names``."""
    values = [getattr(plant, name) for plant in TABLE_I for name in names]
    return PlausibleRange(
        min(values) / GAIN_MARGIN_FACTOR, max(values) * GAIN_MARGIN_FACTOR, unit, reason
    )


MAX_JOINT_ANGLE_RAD = math.pi
"""Half a turn either side of rest: the horizontal shoulder movement cannot go further (the
trunk is in the way), and beyond it an angle would wrap."""

MIN_THETA_MAX_RAD = 0.1
"""A muscle's torque must not vanish within about 6° of rest, or it could not move the arm
measurably out of the rest position (and its safe range would be a few degrees wide)."""

CALCIUM_TIME_CONSTANT_S = (0.01, 0.3)
"""Time constant Tca of the calcium (activation) dynamics: about 10 ms for the fastest
activation to 300 ms for the slowest, fatigued relaxation of stimulated human muscle."""

LAMBDA_LOOP_TIME_CONSTANT_MAX_S = 1.0
"""A closed λ-loop slower than this lags the joint-angle loop it serves (rise time Tr = 0.3 s)."""

_TORQUE_GAIN = _table_span(
    "ks1_J", "ks2_J", unit="1/s²", reason="torque-angle gain per inertia, one decade around Table I"
)
PLANT_RANGES: Mapping[str, PlausibleRange] = {
    "Km_J": _table_span(
        "Km_J", unit="1/s²", reason="elasticity per inertia, one decade around Table I"
    ),
    "Rm_J": _table_span(
        "Rm_J", unit="1/s", reason="viscous friction per inertia, one decade around Table I"
    ),
    "ks1_J": _TORQUE_GAIN,
    "ks2_J": _TORQUE_GAIN,
    "theta_max1": PlausibleRange(
        MIN_THETA_MAX_RAD, MAX_JOINT_ANGLE_RAD, "rad", "adduction boundary, within half a turn"
    ),
    "theta_max2": PlausibleRange(
        -MAX_JOINT_ANGLE_RAD, -MIN_THETA_MAX_RAD, "rad", "abduction boundary, within half a turn"
    ),
}
"""The bounds of the model's mechanical and torque parameters (module docstring)."""


RANGE_OF_MOTION_MIN = PlausibleRange(
    -MAX_JOINT_ANGLE_RAD, 0.0, "rad", "from half a turn of abduction up to the rest angle 0"
)
RANGE_OF_MOTION_MAX = PlausibleRange(
    0.0, MAX_JOINT_ANGLE_RAD, "rad", "from the rest angle 0 up to half a turn of adduction"
)


def check_range_of_motion(angle_min_rad: object, angle_max_rad: object) -> tuple[float, float]:
    """A clinician's range of motion (angle_min_rad, angle_max_rad): within half a turn either
    side of rest and containing the rest angle 0 strictly, so that the arm at rest is inside."""
    low = RANGE_OF_MOTION_MIN.check("angle_min_rad", angle_min_rad)
    high = RANGE_OF_MOTION_MAX.check("angle_max_rad", angle_max_rad)
    if low == 0.0:
        raise ParameterError("angle_min_rad", "must be below the rest angle 0 rad, got 0")
    if high == 0.0:
        raise ParameterError("angle_max_rad", "must be above the rest angle 0 rad, got 0")
    return low, high


def calcium_pole_range(period_s: float = SAMPLE_PERIOD_S) -> PlausibleRange:
    """Bounds of a = Tca/(Tca + Ta): the pole of G*_m = 1/(s Tca + 1), s = (1 − q⁻¹)/Ta
    (the paper's Euler discretisation, eq. 1), for Tca in :data:`CALCIUM_TIME_CONSTANT_S`."""
    fast, slow = CALCIUM_TIME_CONSTANT_S
    return PlausibleRange(
        fast / (fast + period_s),
        slow / (slow + period_s),
        "",
        f"calcium time constant {1e3 * fast:g}–{1e3 * slow:g} ms",
    )


def lambda_pole_range(period_s: float = SAMPLE_PERIOD_S) -> PlausibleRange:
    """Bounds of b_i = exp(−Ta/τ): from 0 (deadbeat, the fastest pole the gain design places)
    to the pole of a λ-loop time constant τ of :data:`LAMBDA_LOOP_TIME_CONSTANT_MAX_S`."""
    tau = LAMBDA_LOOP_TIME_CONSTANT_MAX_S
    return PlausibleRange(
        0.0, math.exp(-period_s / tau), "", f"λ-loop from deadbeat to a time constant of {tau:g} s"
    )


def check_period(Ta: float, period_s: float = SAMPLE_PERIOD_S) -> float:
    """Ta must be the station's control period: the runtime ticks at the model's Ta."""
    value = finite("Ta", Ta)
    if not math.isclose(value, period_s, rel_tol=1e-9, abs_tol=0.0):
        raise ParameterError(
            "Ta", f"must equal the station's control period {period_s:g} s, got {value:g} s"
        )
    return value


def check_plausible_plant(plant: PlantParameters, period_s: float = SAMPLE_PERIOD_S) -> None:
    """Raise a ParameterError for the first field of ``plant`` outside its plausible range.

    Besides each field's range: Rm/J > Ta·Km/J, so that the Euler-discretised mechanics the
    joint-angle controller cancels (control_core.joint_angle, constant term Km Ta² − Rm Ta + 1
    of magnitude < 1) is asymptotically stable.
    """
    check_period(plant.Ta, period_s)
    for name, bound in PLANT_RANGES.items():
        bound.check(name, getattr(plant, name))
    calcium_pole_range(period_s).check("a", plant.a)
    for name in ("b1", "b2"):
        lambda_pole_range(period_s).check(name, getattr(plant, name))
    if not plant.Rm_J > plant.Ta * plant.Km_J:
        raise ParameterError(
            "Rm_J",
            f"must exceed Ta·Km_J = {plant.Ta * plant.Km_J:g} 1/s (with Km_J = {plant.Km_J:g}) "
            f"for the discretised arm to be stable, got {plant.Rm_J:g}",
        )


def check_plausible_parameter_set(
    parameter_set: ParameterSet, period_s: float = SAMPLE_PERIOD_S
) -> ParameterSet:
    """``parameter_set`` unchanged if its plant is plausible (:func:`check_plausible_plant`)."""
    check_plausible_plant(parameter_set.plant, period_s)
    return parameter_set


LAMBDA_FEATURE_MAX = 1.5
"""Largest λ level of a calibration: normalised recruitment is 1 at full recruitment; the rest
leaves room for a feature-level λ̂ with gain and offset above one, and a raw mean rectified
eEMG in volts stays far below it (the amplifier's input range is 0.1 V)."""

LAMBDA_LEVEL = PlausibleRange(0.0, LAMBDA_FEATURE_MAX, "", "normalised eEMG")
NORMALISED_INTENSITY = PlausibleRange(0.0, 1.0, "", "normalised stimulation intensity")

MAX_LAMBDA_GAIN = 5.0
"""Largest λ-controller gain kg (v per λ unit): kg = (1 − p)/rc′ with p ≥ 0 needs a slope
rc′ ≥ 0.2 for this, i.e. a recruitment of at least 0.2 over the whole intensity range; a muscle
that responds less cannot be λ-controlled (the iterative tuning stops at the same gain)."""

LAMBDA_GAIN = PlausibleRange(0.0, MAX_LAMBDA_GAIN, "v per λ unit", "a usable λ-loop")


def check_plausible_calibration(values: Mapping[str, Any]) -> None:
    """Raise a ParameterError (field named as in ``values``, dotted) for an implausible value.

    ``values``: ``lambda_base``, ``lambda_max``, optionally ``noise_std``, the recruitment
    ``curve`` and the λ-``controller`` as plain mappings (server.services.calibration). Rules:
    0 ≤ λ_base < λ_max ≤ :data:`LAMBDA_FEATURE_MAX`; noise_std at most (λ_max − λ_base)/SNR with
    the λ-range calibration's minimum SNR; 0 ≤ threshold < saturation ≤ 1 (the calibration ramp
    ends at v ≤ 1 and needs a plateau above saturation); 0 < kg ≤ :data:`MAX_LAMBDA_GAIN` and,
    with a curve, kg·max rc′ < 2 (the pole 1 − kg·rc′ inside the unit circle everywhere on the
    curve); the curve's threshold below v_max, or the controller could never recruit the muscle.
    """
    base = LAMBDA_LEVEL.check("lambda_base", values["lambda_base"])
    top = LAMBDA_LEVEL.check("lambda_max", values["lambda_max"])
    if not top > base:
        raise ParameterError("lambda_max", f"must exceed lambda_base ({base:g}), got {top:g}")
    if values.get("noise_std") is not None:
        snr = DEFAULT_MIN_RESPONSE_SNR
        largest = (top - base) / snr
        reason = f"at most (lambda_max − lambda_base)/{snr:g}, the calibration's minimum SNR"
        PlausibleRange(0.0, largest, "", reason).check("noise_std", values["noise_std"])
    curve = None
    if values.get("curve") is not None:
        try:
            curve = _plausible_curve(values["curve"])
        except ParameterError as error:
            raise ParameterError(f"curve.{error.field}", error.reason) from None
    if values.get("controller") is not None:
        try:
            _check_controller(values["controller"], curve)
        except ParameterError as error:
            raise ParameterError(f"controller.{error.field}", error.reason) from None


def _plausible_curve(raw: Mapping[str, Any]) -> RecruitmentCurve:
    curve = RecruitmentCurve(**raw)
    NORMALISED_INTENSITY.check("threshold", curve.threshold)
    NORMALISED_INTENSITY.check("saturation", curve.saturation)
    LAMBDA_LEVEL.check("lambda_max", curve.lambda_max)
    return curve


def _check_controller(raw: Mapping[str, Any], curve: RecruitmentCurve | None) -> None:
    params = LambdaControllerParams(**raw)
    LAMBDA_GAIN.check("gain", params.gain)
    if curve is None:
        return
    if not params.gain * curve.max_slope < STABILITY_LIMIT_LOOP_GAIN:
        raise ParameterError(
            "gain",
            f"must be below {STABILITY_LIMIT_LOOP_GAIN / curve.max_slope:.4g} so that the "
            f"λ-loop's pole 1 − gain·rc′ stays inside the unit circle on the whole curve "
            f"(max rc′ = {curve.max_slope:.4g}), got {params.gain:g}",
        )
    if not curve.threshold < params.v_max:
        raise ParameterError(
            "v_max",
            f"must exceed the curve's threshold ({curve.threshold:g}), or the muscle is never "
            f"recruited, got {params.v_max:g}",
        )
