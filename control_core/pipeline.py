"""One control tick: eEMG → joint-angle controller → linearizer → λ-controllers → charge map.

DESIGN.md §3 is the data flow this module implements; the blocks are the paper's (Klauer et
al., Sec. III–V) and the λ-control layer beneath them (DESIGN.md §5):

    eEMG frame_i       → λ̂_i                           control_core.emg (§5)
    θ_ref              → Td          (Sec. V, eq. 24)   control_core.joint_angle   [angle control]
    (Td, Tcc_d, θ, θ̇)  → r_λi        (Sec. IV, eqs. 10, 11, 22, 23)  control_core.linearizing
    (r_λi, λ̂_i)        → v_i         (§5, clamped integral law)      control_core.lambda_control
    v_i                → (current_mA, pulse_width_us)_i              control_core.stimulation

:meth:`ControlPipeline.step` returns the commands *before* the safety guard (DESIGN.md §6: the
guard is the one place that clamps) and a flat record of every signal of the tick, with the
fixed schema :data:`RECORD_FIELDS` (one schema for ring buffer, recorder and WebSocket).

Timing (control_core/signals.py): the λ̂(k) seen at tick k was evoked by the pulse of tick k−1,
λ̂(k) = rc(v(k−1)); the pulse computed at tick k is applied at the start of tick k.

Phases (:class:`PipelinePhase`) and the switching policy
----------------------------------------------------------
A phase requested in the setpoints of tick k is the phase of tick k (the record of tick k
shows it): switching happens only between two calls of ``step``. No switch makes the stimulation
jump; the rules, per muscle, are:

* **Transition ramp.** Whenever a muscle is not driven by a law of the current phase, its
  intensity moves towards the phase's rest level at ``PipelineConfig.transition_dv_per_tick``
  (default 0.02 per tick = 200 nC per tick with the default 20 mA × 0–500 µs charge map). Every
  law starts from the intensity it finds, so a switch never moves v by more than that slew.
* **REST**: both muscles ramp down to v = 0 (no pulses) — arming starts at zero (DESIGN.md §6)
  and a resting subject gets no stimulation. Stimulation is ramped down, never cut.
* **λ-range calibration** (:class:`~control_core.calibration.LambdaRangeCalibration`, open-loop
  ramp): the other muscle ramps to 0, the addressed muscle ramps to the procedure's first
  intensity v_baseline; the procedure starts once both are there. When it ends (the machine
  would command v = 0 at once) the muscle ramps to 0 instead. ``Setpoints.muscle = None`` runs
  muscle 1, then muscle 2.
* **λ-gain tuning**: pole placement kg = (1 − p)/rc′(v_op) on the calibrated curve
  (:func:`~control_core.calibration.design_gain_from_curve`), target pole p = the plant's b_i
  by default, so that the closed λ-loop is the first-order muscle model of eq. (7) the
  linearizer inverts. Optionally the iterative step tests of
  :class:`~control_core.calibration.LambdaGainTuning`, started bumplessly at the feed-forward
  v0 = rc⁻¹(λ_low) after a transition ramp to it.
* **Angle / torque control** (closed loop). Entering from an open-loop phase, both muscles
  first ramp to v_min (the λ-controllers' floor, DESIGN.md §5: pulses, hence M-waves, stay
  present). At the hand-over tick: the λ-controllers restart from the v they find (bumpless,
  ``LambdaController.reset(v)``); the linearizer's internal muscle model (eqs. 7–8) is set to
  the measured state λ_i = σ_i = λ̂_i, so that the first r_λi equals λ̂_i when the demand is
  the torque the model already produces; the joint-angle controller is reset at the measured θ
  (``reset(theta0)``, eq. 24 at steady state). Then Td and Tcc_d are blended from the values
  the loop had (the model's T and Tcc at hand-over, or the last applied ones when coming from
  the other closed-loop phase) to the requested ones over ``blend_ticks`` ticks, with the
  smooth weight 3x² − 2x³ (the two-step inversion would turn a kink of the demand into a jump
  of r_λ), and v moves by at most the transition slew per tick while it lasts and afterwards
  until a tick passes in which neither λ-loop needs the limit (``transition_limited_i``):
  the end of the transition is then no jump either. During the
  blend the joint-angle controller is conditioned on the torque actually achieved (its
  anti-windup input), so it neither winds up nor jumps when the blend ends. Switching between
  angle and torque control keeps the λ-controllers and the linearizer running.

Per-subject values (λ-range calibration, recruitment curve, λ-gain) live in
:class:`PipelineConfig`; ``with_calibration`` / ``with_lambda_gain`` return a new config, and
:attr:`ControlPipeline.results` holds what the procedures of this session found. With
``apply_results`` (default) a successful procedure also updates the pipeline's own config at
once, so that the following phases use it; the runner stores ``results`` per subject and muscle
and starts the next session from ``results.apply_to(config)``.

Feature-level mode: when ``Measurement.lambda_features`` is given, λ̂_i is that value (None or
non-finite = invalid) and no eEMG processing runs; the calibration then sees λ̂ as its
feature, and its result is applied in λ̂ units (``feature_level=True``).

λ̂ invalid: the λ-controller holds v (DESIGN.md §5) and the record counts the consecutive
invalid measurements (missing or bad frame, None feature) after delivered pulses
(``lambda_invalid_count_i``; ticks without a pulse neither count nor reset it), so that the
supervisor can fault after N (DESIGN.md §6, invariant 3). In raw mode an uncalibrated muscle
has no λ̂ (``lambda_valid_i`` = 0) but is no sensor fault; closed loop is refused then. An
invalid angle holds the last valid θ, θ̇ and is flagged (``angle_valid``) for the supervisor.
A refused phase request (no λ-gain, no curve for tuning, no eEMG calibration in raw mode)
leaves the phase unchanged and sets ``phase_rejected``; it is retried every tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum, StrEnum
from typing import NamedTuple

from control_core.calibration import (
    CalibrationFailure,
    CalibrationOutput,
    LambdaGainDesign,
    LambdaGainTuning,
    LambdaGainTuningParams,
    LambdaGainTuningResult,
    LambdaRangeCalibration,
    LambdaRangeParams,
    LambdaRangeResult,
    Phase,
    design_gain_from_curve,
)
from control_core.emg import EmgCalibration, EmgEstimator, EmgParams
from control_core.errors import ParameterError
from control_core.joint_angle import AngleControlOutput, JointAngleController, make_angle_controller
from control_core.lambda_control import (
    DEFAULT_V_MAX,
    DEFAULT_V_MIN,
    LambdaController,
    LambdaControllerParams,
)
from control_core.linearizing import (
    LinearizerCase,
    LinearizerOptions,
    LinearizerOutput,
    LinearizingController,
)
from control_core.parameters import PRESETS, ParameterSet
from control_core.recruitment import RecruitmentCurve
from control_core.signals import ChannelPulse, Measurement
from control_core.stimulation import ChargeMap

DEFAULT_TRANSITION_DV_PER_TICK = 0.02
"""Slew of the transition ramps [v per tick]: 200 nC per tick on the default charge map (20 mA ×
0–500 µs), v_min = 0.1 reached from rest in 5 ticks (0.18 s), full intensity ramped out in 50
ticks (1.8 s). Below the calibration's own ramp-down slope (0.035 per tick, notes §1.4)."""

DEFAULT_BLEND_TICKS = 28
"""Ticks over which Td and Tcc_d are blended in on entering closed loop: about 1 s (28 Ta)."""

_RAMP_EPS = 1e-12
"""Intensities closer than this count as equal (ramp arrival)."""


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ParameterError(name, f"must be a finite number, got {value!r}")
    return float(value)


def _muscle_index(muscle: object) -> int:
    if muscle not in (1, 2) or isinstance(muscle, bool):
        raise ParameterError("muscle", f"must be 1 (anterior) or 2 (posterior), got {muscle!r}")
    return 0 if muscle == 1 else 1


# ---------------------------------------------------------------------------------------------
# Phases, setpoints, configuration


class PipelinePhase(StrEnum):
    """What the pipeline does this tick (module docstring, "Phases")."""

    LAMBDA_RANGE_CALIBRATION = "lambda_range_calibration"
    LAMBDA_GAIN_TUNING = "lambda_gain_tuning"
    ANGLE_CONTROL = "angle_control"
    TORQUE_CONTROL = "torque_control"
    REST = "rest"


PHASE_CODES: dict[PipelinePhase, float] = {
    PipelinePhase.REST: 0.0,
    PipelinePhase.LAMBDA_RANGE_CALIBRATION: 1.0,
    PipelinePhase.LAMBDA_GAIN_TUNING: 2.0,
    PipelinePhase.ANGLE_CONTROL: 3.0,
    PipelinePhase.TORQUE_CONTROL: 4.0,
}
"""The record's ``phase`` and ``phase_requested`` codes."""

LINEARIZER_CASE_CODES: dict[LinearizerCase, float] = {
    LinearizerCase.UNCONSTRAINED: 0.0,
    LinearizerCase.CASE_1: 1.0,
    LinearizerCase.CASE_2: 2.0,
    LinearizerCase.CASE_3_1: 3.0,
    LinearizerCase.CASE_3_2: 4.0,
    LinearizerCase.OUT_OF_RANGE: 5.0,
}
"""The record's ``linearizer_case`` codes (Sec. IV-A); −1 = linearizer not running."""

LINEARIZER_INACTIVE = -1.0

CALIBRATION_STEP_CODES: dict[str, float] = {
    Phase.BASELINE.value: 1.0,
    Phase.RAMP_UP.value: 2.0,
    Phase.RAMP_DOWN.value: 3.0,
    Phase.STEP_TEST.value: 4.0,
    Phase.DONE.value: 5.0,
    Phase.ABORTED.value: 6.0,
}
"""The record's ``calibration_step`` codes (control_core.calibration.Phase); 0 = none."""


class Stage(IntEnum):
    """Per-muscle stage in the record (``stage1``, ``stage2``)."""

    IDLE = 0
    """At the phase's rest level (v = 0), or waiting."""
    RAMP = 1
    """Transition ramp towards the level the next law starts from."""
    ACTIVE = 2
    """The phase's law drives v (procedure or λ-controller)."""


@dataclass(frozen=True, slots=True)
class Setpoints:
    """The clinician's / protocol's request for one tick.

    Attributes:
        phase: the phase of this tick (switches happen only between ticks).
        theta_ref: joint-angle reference [rad] (angle control).
        Td: desired accelerating torque per unit J [rad/s²] (torque control).
        Tcc_d: desired co-contraction torque per unit J [rad/s²], ≥ 0 (angle and torque control).
        muscle: the muscle a calibration or tuning phase addresses, 1 or 2; None = both, in
            sequence 1 then 2. Ignored by the other phases.
    """

    phase: PipelinePhase = PipelinePhase.REST
    theta_ref: float = 0.0
    Td: float = 0.0
    Tcc_d: float = 0.0
    muscle: int | None = None

    def __post_init__(self) -> None:
        if type(self.phase) is not PipelinePhase:
            try:
                object.__setattr__(self, "phase", PipelinePhase(self.phase))
            except ValueError:
                allowed = ", ".join(p.value for p in PipelinePhase)
                raise ParameterError(
                    "phase", f"unknown phase {self.phase!r}; use {allowed}"
                ) from None
        for name in ("theta_ref", "Td", "Tcc_d"):
            value = getattr(self, name)
            if type(value) is not float or not math.isfinite(value):
                object.__setattr__(self, name, _finite(name, value))
        if self.Tcc_d < 0.0:
            raise ParameterError("Tcc_d", f"co-contraction must be >= 0, got {self.Tcc_d:g}")
        if self.muscle is not None:
            _muscle_index(self.muscle)


@dataclass(frozen=True, slots=True)
class GainTuningProcedure:
    """How the λ-gain tuning phase designs kg for one muscle (DESIGN.md §5; notes §1.3–1.4).

    Attributes:
        pole: target closed-loop pole p of the λ-loop; None = the plant's b_i (eq. 7), so the
            λ-loop is the model the linearizer inverts.
        lambda_operating: λ at which the curve's slope is taken (``design_gain_from_curve``).
        robust: design on the curve's maximum slope (stable on the whole curve).
        iterative: refine kg by closed-loop step tests (``LambdaGainTuning``), else the pole
            placement alone (no stimulation).
        lambda_low, lambda_high, ticks_per_level, max_iterations, pole_tolerance, gain_max:
            the step tests' parameters (``LambdaGainTuningParams``).
    """

    pole: float | None = None
    lambda_operating: float = 0.5
    robust: bool = False
    iterative: bool = False
    lambda_low: float = 0.3
    lambda_high: float = 0.6
    ticks_per_level: int = 27
    max_iterations: int = 6
    pole_tolerance: float = 0.03
    gain_max: float = 5.0

    def __post_init__(self) -> None:
        if self.pole is not None:
            pole = _finite("pole", self.pole)
            if not 0.0 <= pole < 1.0:
                raise ParameterError("pole", f"needs 0 <= pole < 1, got {pole:g}")
            object.__setattr__(self, "pole", pole)
        lam = _finite("lambda_operating", self.lambda_operating)
        if not 0.0 < lam < 1.0:
            raise ParameterError("lambda_operating", f"needs 0 < lambda_operating < 1, got {lam:g}")
        for name in ("robust", "iterative"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(name, "must be true or false")
        low = _finite("lambda_low", self.lambda_low)
        high = _finite("lambda_high", self.lambda_high)
        if not 0.0 <= low < high <= 1.0:
            raise ParameterError("lambda_high", "needs 0 <= lambda_low < lambda_high <= 1")
        for name, minimum in (("ticks_per_level", 4), ("max_iterations", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ParameterError(name, f"must be an integer >= {minimum}, got {value!r}")
        tol = _finite("pole_tolerance", self.pole_tolerance)
        if not 0.0 < tol < 1.0:
            raise ParameterError("pole_tolerance", f"needs 0 < pole_tolerance < 1, got {tol:g}")
        if _finite("gain_max", self.gain_max) <= 0.0:
            raise ParameterError("gain_max", "must be positive")


@dataclass(frozen=True, slots=True)
class MuscleConfig:
    """Everything per muscle: eEMG, calibration, λ-controller, charge map, procedures.

    Attributes:
        charge_map: v → pulse (control_core.stimulation).
        emg: eEMG processing parameters (control_core.emg).
        emg_calibration: λ_base, λ_max of the feature [V]; None = uncalibrated, so raw-mode
            λ̂ is invalid (the feature is still computed, for the calibration).
        recruitment_curve: rc(v) in λ̂ units, from the λ-range calibration; needed for tuning.
        lambda_gain: kg of the λ-controller; None = not tuned, closed loop is refused.
        v_min, v_max: clamp of the λ-controller (DESIGN.md §5).
        lambda_range: the λ-range calibration's sequence and acceptance criteria.
        gain_tuning: the λ-gain tuning procedure.
    """

    charge_map: ChargeMap = field(default_factory=ChargeMap)
    emg: EmgParams = field(default_factory=EmgParams)
    emg_calibration: EmgCalibration | None = None
    recruitment_curve: RecruitmentCurve | None = None
    lambda_gain: float | None = None
    v_min: float = DEFAULT_V_MIN
    v_max: float = DEFAULT_V_MAX
    lambda_range: LambdaRangeParams = field(default_factory=LambdaRangeParams)
    gain_tuning: GainTuningProcedure = field(default_factory=GainTuningProcedure)

    def __post_init__(self) -> None:
        for name, kind in (
            ("charge_map", ChargeMap),
            ("emg", EmgParams),
            ("lambda_range", LambdaRangeParams),
            ("gain_tuning", GainTuningProcedure),
        ):
            if not isinstance(getattr(self, name), kind):
                raise ParameterError(name, f"must be a {kind.__name__}")
        if self.emg_calibration is not None and not isinstance(
            self.emg_calibration, EmgCalibration
        ):
            raise ParameterError("emg_calibration", "must be an EmgCalibration or None")
        if self.recruitment_curve is not None and not isinstance(
            self.recruitment_curve, RecruitmentCurve
        ):
            raise ParameterError("recruitment_curve", "must be a RecruitmentCurve or None")
        # LambdaControllerParams validates gain and the clamp with the λ-controller's rules.
        params = LambdaControllerParams(
            1.0 if self.lambda_gain is None else self.lambda_gain, self.v_min, self.v_max
        )
        if self.lambda_gain is not None:
            object.__setattr__(self, "lambda_gain", params.gain)
        object.__setattr__(self, "v_min", params.v_min)
        object.__setattr__(self, "v_max", params.v_max)

    @property
    def lambda_control(self) -> LambdaControllerParams | None:
        """The λ-controller's parameters, or None while kg is not known."""
        if self.lambda_gain is None:
            return None
        return LambdaControllerParams(self.lambda_gain, self.v_min, self.v_max)


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    """The frozen, validated configuration of one :class:`ControlPipeline`.

    Attributes:
        parameters: plant model (linearizer, eqs. 7–11, 22–23) and joint-angle controller spec
            (Sec. V); Table I(b) by default.
        linearizer: options of the linearizer (constraint extension, r_max, T(k) source).
        muscles: muscle 1 (anterior deltoid, adduction) and muscle 2 (posterior, abduction).
        transition_dv_per_tick: slew of the transition ramps (module docstring).
        blend_ticks: ticks of the Td/Tcc_d blend on entering closed loop (0 = none).
        apply_results: apply a successful calibration/tuning to this pipeline's config at once.
    """

    parameters: ParameterSet = field(default_factory=lambda: PRESETS["table-1b"])
    linearizer: LinearizerOptions = field(default_factory=LinearizerOptions)
    muscles: tuple[MuscleConfig, MuscleConfig] = field(
        default_factory=lambda: (MuscleConfig(), MuscleConfig())
    )
    transition_dv_per_tick: float = DEFAULT_TRANSITION_DV_PER_TICK
    blend_ticks: int = DEFAULT_BLEND_TICKS
    apply_results: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.parameters, ParameterSet):
            raise ParameterError("parameters", "must be a ParameterSet")
        if not isinstance(self.linearizer, LinearizerOptions):
            raise ParameterError("linearizer", "must be LinearizerOptions")
        muscles = tuple(self.muscles)
        if len(muscles) != 2 or not all(isinstance(m, MuscleConfig) for m in muscles):
            raise ParameterError("muscles", "needs exactly two MuscleConfig entries")
        object.__setattr__(self, "muscles", muscles)
        dv = _finite("transition_dv_per_tick", self.transition_dv_per_tick)
        if not 0.0 < dv <= 1.0:
            raise ParameterError("transition_dv_per_tick", f"needs 0 < dv <= 1, got {dv:g}")
        object.__setattr__(self, "transition_dv_per_tick", dv)
        ticks = self.blend_ticks
        if isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 0:
            raise ParameterError("blend_ticks", f"must be an integer >= 0, got {ticks!r}")
        if not isinstance(self.apply_results, bool):
            raise ParameterError("apply_results", "must be true or false")

    def muscle(self, muscle: int) -> MuscleConfig:
        """The configuration of muscle 1 or 2."""
        return self.muscles[_muscle_index(muscle)]

    def with_muscle(self, muscle: int, **changes: object) -> PipelineConfig:
        """A new config with fields of muscle 1 or 2 replaced (validated; unknown field = error)."""
        i = _muscle_index(muscle)
        known = set(MuscleConfig.__dataclass_fields__)
        for name in changes:
            if name not in known:
                raise ParameterError(name, "unknown field of MuscleConfig")
        updated = replace(self.muscles[i], **changes)  # type: ignore[arg-type]
        muscles = (updated, self.muscles[1]) if i == 0 else (self.muscles[0], updated)
        return replace(self, muscles=muscles)

    def with_calibration(
        self, muscle: int, result: LambdaRangeResult, *, feature_level: bool = False
    ) -> PipelineConfig:
        """Load a λ-range calibration (notes §1.4): the eEMG range and the recruitment curve.

        From raw eEMG (default) the result's λ_base, λ_max [V] become the normalisation of λ̂
        (notes §2.3 step 6) and its curve (normalised, λ_max = 1) the curve in λ̂ units. With
        ``feature_level=True`` (calibrated on ``Measurement.lambda_features``) λ̂ needs no
        normalisation: only the curve is taken, rescaled to λ̂ units (its amplitude
        λ_max − λ_base); an offset does not change the slope the gain design needs.
        """
        if not isinstance(result, LambdaRangeResult):
            raise ParameterError("result", "must be a LambdaRangeResult")
        if feature_level:
            amplitude = result.lambda_max - result.lambda_base
            c = result.curve
            curve = RecruitmentCurve(c.shape, c.threshold, c.saturation, amplitude * c.lambda_max)
            return self.with_muscle(muscle, recruitment_curve=curve)
        return self.with_muscle(
            muscle,
            emg_calibration=EmgCalibration(result.lambda_base, result.lambda_max),
            recruitment_curve=result.curve,
        )

    def with_lambda_gain(self, muscle: int, gain: float) -> PipelineConfig:
        """Load a λ-controller gain kg (from pole placement or iterative tuning)."""
        return self.with_muscle(muscle, lambda_gain=gain)


# ---------------------------------------------------------------------------------------------
# Outputs


class Commands(NamedTuple):
    """Stimulation commands of one tick, before the safety guard (DESIGN.md §3, §6)."""

    pulses: tuple[ChannelPulse, ChannelPulse]
    """Per channel (muscle 1, muscle 2); a zero pulse width means no pulse."""
    v: tuple[float, float]
    """The normalised intensities the pulses were mapped from."""


class StepResult(NamedTuple):
    """What :meth:`ControlPipeline.step` returns."""

    commands: Commands
    record: dict[str, float]
    """Every signal of the tick, keys :data:`RECORD_FIELDS` in that order, all finite floats."""
    phase: PipelinePhase


@dataclass(frozen=True, slots=True)
class MuscleResults:
    """What this session's procedures found for one muscle (None = not run / failed)."""

    lambda_range: LambdaRangeResult | None = None
    lambda_range_feature_level: bool = False
    """The calibration ran on feature-level λ̂ (``PipelineConfig.with_calibration``)."""
    lambda_range_failure: CalibrationFailure | None = None
    gain_design: LambdaGainDesign | None = None
    gain_tuning: LambdaGainTuningResult | None = None
    gain_failure: CalibrationFailure | None = None

    @property
    def gain(self) -> float | None:
        """kg found: the iterative tuning's if it ran, else the pole placement's."""
        if self.gain_tuning is not None:
            return self.gain_tuning.gain
        return None if self.gain_design is None else self.gain_design.gain


@dataclass(frozen=True, slots=True)
class PipelineResults:
    """The per-muscle results of this session, for the runner to store and apply."""

    muscle1: MuscleResults = field(default_factory=MuscleResults)
    muscle2: MuscleResults = field(default_factory=MuscleResults)

    def muscle(self, muscle: int) -> MuscleResults:
        return (self.muscle1, self.muscle2)[_muscle_index(muscle)]

    def apply_to(self, config: PipelineConfig) -> PipelineConfig:
        """``config`` with every successful result loaded (calibration, then gain)."""
        for number, res in ((1, self.muscle1), (2, self.muscle2)):
            if res.lambda_range is not None:
                config = config.with_calibration(
                    number, res.lambda_range, feature_level=res.lambda_range_feature_level
                )
            if res.gain is not None:
                config = config.with_lambda_gain(number, res.gain)
        return config


RECORD_FIELDS: tuple[str, ...] = (
    "t",
    "tick",
    "phase",
    "phase_requested",
    "phase_rejected",
    "stage1",
    "stage2",
    "closed_loop",
    "blend",
    "theta",
    "theta_dot",
    "angle_valid",
    "theta_ref",
    "theta_nom",
    "theta_ref_filtered",
    "angle_error",
    "Td_source",
    "Td",
    "T_est",
    "Tcc_d",
    "Tcc_est",
    "theta_pred",
    "T1_min",
    "T2_min",
    "lambda_hat1",
    "lambda_hat2",
    "lambda_valid1",
    "lambda_valid2",
    "feature1",
    "feature2",
    "lambda_invalid_count1",
    "lambda_invalid_count2",
    "r_lambda1",
    "r_lambda2",
    "r_lambda1_demand",
    "r_lambda2_demand",
    "linearizer_case",
    "lin_lower1",
    "lin_upper1",
    "lin_lower2",
    "lin_upper2",
    "lin_feasible",
    "lambda_gain1",
    "lambda_gain2",
    "lambda_held1",
    "lambda_held2",
    "lambda_sat_low1",
    "lambda_sat_low2",
    "lambda_sat_high1",
    "lambda_sat_high2",
    "transition_limited1",
    "transition_limited2",
    "v1",
    "v2",
    "current_mA1",
    "current_mA2",
    "pulse_width_us1",
    "pulse_width_us2",
    "charge_nC1",
    "charge_nC2",
    "calibration_muscle",
    "calibration_step",
    "calibration_progress",
    "calibration_iteration",
    "calibration_done",
    "calibration_failed",
)
"""The record's schema: the same keys, in this order, every tick (module docstring).

Units: t [s]; θ [rad], θ̇ [rad/s]; torques per unit J [rad/s²]; λ̂, r_λ, features normalised
(raw-mode features in V); v normalised; current_mA, pulse_width_us, charge_nC. Booleans are
0.0/1.0; ``phase`` codes :data:`PHASE_CODES`, ``linearizer_case`` codes
:data:`LINEARIZER_CASE_CODES` (−1: not running), ``stage_i`` codes :class:`Stage`,
``calibration_step`` codes :data:`CALIBRATION_STEP_CODES`. Signals of a block that does not run
this tick are 0.0 (``theta_ref`` is the setpoint as given).
"""

_OPEN_LOOP = (0.0,) * 23  # the closed-loop signals of a tick without closed loop (see _loop)
_NO_PROCEDURE = (0.0,) * 6  # the calibration signals outside calibration and tuning


def _toward(v: float, target: float, dv: float) -> float:
    """One transition-ramp step of v towards target, at most dv."""
    if v < target - dv:
        return v + dv
    if v > target + dv:
        return v - dv
    return target


# ---------------------------------------------------------------------------------------------
# The pipeline


class ControlPipeline:
    """DESIGN.md §3, one tick per :meth:`step`; pure, deterministic, no I/O or clock.

    State: the phase and its procedure, the intensities v_i of the last tick, the λ-controllers,
    the linearizer's internal muscle model, the joint-angle controller, the eEMG estimators and
    the consecutive-invalid counters.
    """

    def __init__(self, config: PipelineConfig) -> None:
        if not isinstance(config, PipelineConfig):
            raise ParameterError("config", "must be a PipelineConfig")
        self._config = config
        self._build(config)
        self._results = [MuscleResults(), MuscleResults()]
        self._init_state()

    # -- configuration ------------------------------------------------------------------

    def _build(self, config: PipelineConfig) -> None:
        plant = config.parameters.plant
        self._plant = plant
        self._linearizer = LinearizingController(plant, config.linearizer)
        self._angle: JointAngleController = make_angle_controller(
            plant, config.parameters.controller
        )
        self._emg = [
            EmgEstimator(m.emg, m.emg_calibration or EmgCalibration(0.0, 1.0))
            for m in config.muscles
        ]
        self._calibrated = [m.emg_calibration is not None for m in config.muscles]
        self._maps = [m.charge_map for m in config.muscles]
        self._lambda_params = [m.lambda_control for m in config.muscles]
        self._gains = tuple(m.lambda_gain or 0.0 for m in config.muscles)
        self._controllers = [
            LambdaController(p or LambdaControllerParams(1.0, m.v_min, m.v_max))
            for p, m in zip(self._lambda_params, config.muscles, strict=True)
        ]

    def _init_state(self) -> None:
        self._tick = 0
        self._phase = PipelinePhase.REST
        self._request: tuple[PipelinePhase, int | None] = (PipelinePhase.REST, None)
        self._v = [0.0, 0.0]
        self._theta = 0.0
        self._theta_dot = 0.0
        self._invalid = [0, 0]
        self._last_lambda = [0.0, 0.0]
        # closed loop
        self._loop_active = False
        self._blend_n = 0
        self._slew_limiting = False
        self._Td_start = 0.0
        self._Tcc_start = 0.0
        self._last_Td = 0.0
        self._last_Tcc = 0.0
        self._achieved: float | None = None
        # procedures (calibration / tuning)
        self._queue: list[int] = []
        self._proc_muscle: int | None = None
        self._proc_start_v = 0.0
        self._machine: LambdaRangeCalibration | LambdaGainTuning | None = None
        self._proc_ticks = 0
        self._proc_total = 1
        self._proc_done = False
        self._proc_failed = False
        self._proc_closing = False
        self._proc_out: CalibrationOutput | None = None
        self._tuning_params: LambdaGainTuningParams | None = None

    @property
    def config(self) -> PipelineConfig:
        """The configuration in use (updated by ``apply_results`` and :meth:`reconfigure`)."""
        return self._config

    @property
    def phase(self) -> PipelinePhase:
        """The phase of the last tick."""
        return self._phase

    @property
    def results(self) -> PipelineResults:
        """What this session's calibration and tuning procedures found, per muscle."""
        return PipelineResults(self._results[0], self._results[1])

    @property
    def v(self) -> tuple[float, float]:
        """The intensities commanded at the last tick."""
        return (self._v[0], self._v[1])

    def reset(self) -> None:
        """Back to REST with v = 0 and fresh controllers (a new session on the same config)."""
        self._build(self._config)
        self._init_state()

    def reconfigure(self, config: PipelineConfig) -> None:
        """Use ``config`` from the next tick on, bumplessly where the blocks allow it.

        The λ-controllers keep their v (``set_params``) and the eEMG estimators their filter
        state (``set_calibration``) when only calibration, gains or limits change. A new plant
        model or new linearizer options rebuild the linearizer and the joint-angle controller;
        a running closed loop is then handed over again as on entry (module docstring).
        """
        if not isinstance(config, PipelineConfig):
            raise ParameterError("config", "must be a PipelineConfig")
        old = self._config
        self._config = config
        if config.parameters != old.parameters or config.linearizer != old.linearizer:
            self._plant = config.parameters.plant
            self._linearizer = LinearizingController(self._plant, config.linearizer)
            self._angle = make_angle_controller(self._plant, config.parameters.controller)
            self._loop_active = False
        for i, (m, m_old) in enumerate(zip(config.muscles, old.muscles, strict=True)):
            if m.emg != m_old.emg:
                self._emg[i] = EmgEstimator(m.emg, m.emg_calibration or EmgCalibration(0.0, 1.0))
            elif m.emg_calibration is not None:
                self._emg[i].set_calibration(m.emg_calibration)
            self._calibrated[i] = m.emg_calibration is not None
            self._maps[i] = m.charge_map
            params = m.lambda_control
            self._lambda_params[i] = params
            if params is not None:
                self._controllers[i].set_params(params)
            if self._loop_active and params is None:
                self._loop_active = False
        self._gains = tuple(m.lambda_gain or 0.0 for m in config.muscles)

    def _store(self, i: int, **changes: object) -> None:
        self._results[i] = replace(self._results[i], **changes)  # type: ignore[arg-type]

    # -- one tick ---------------------------------------------------------------------------

    def step(self, measurement: Measurement, setpoints: Setpoints) -> StepResult:
        """One tick (DESIGN.md §3): measurement and setpoints in, commands and record out.

        Written flat for speed (the closed loop runs in a simulation ≥ 1000× real time):
        no allocation beyond the record, the commands and the blocks' own outputs.
        """
        k = self._tick
        self._tick = k + 1
        isfinite = math.isfinite

        # Angle: hold the last valid value (the supervisor faults on angle_valid = 0).
        theta = measurement.theta_rad
        theta_dot = measurement.theta_dot_rad_s
        if measurement.angle_valid and isfinite(theta) and isfinite(theta_dot):
            angle_valid = 1.0
            self._theta = theta
            self._theta_dot = theta_dot
        else:
            angle_valid = 0.0
            theta = self._theta
            theta_dot = self._theta_dot

        # λ̂_i (DESIGN.md §5): feature-level λ̂ given directly, or the eEMG frame.
        features = measurement.lambda_features
        if features is not None:
            x1, x2 = features
            valid1 = x1 is not None and isfinite(x1)
            valid2 = x2 is not None and isfinite(x2)
            lam1 = feat1 = float(x1) if valid1 else 0.0  # type: ignore[arg-type]
            lam2 = feat2 = float(x2) if valid2 else 0.0  # type: ignore[arg-type]
            fvalid1, fvalid2 = valid1, valid2
        else:
            lam1, valid1, feat1, fvalid1 = self._estimate(0, measurement.emg_frames[0])
            lam2, valid2, feat2, fvalid2 = self._estimate(1, measurement.emg_frames[1])
        # λ̂(k) answers the pulse of tick k−1: count invalid measurements (missing, bad frame)
        # only after a delivered pulse. An uncalibrated λ̂ is no sensor fault and not counted.
        v = self._v
        invalid = self._invalid
        if valid1:
            self._last_lambda[0] = lam1
        if fvalid1:
            invalid[0] = 0
        elif v[0] > 0.0:
            invalid[0] += 1
        if fvalid2:
            invalid[1] = 0
        elif v[1] > 0.0:
            invalid[1] += 1
        if valid2:
            self._last_lambda[1] = lam2
        lam = (lam1, lam2)
        lam_valid = (valid1, valid2)

        # Phase request: takes effect in this tick (a tick boundary).
        requested = setpoints.phase
        rejected = 0.0
        if requested is not self._request[0] or (
            requested in _PROCEDURES and setpoints.muscle != self._request[1]
        ):
            if self._refusal(requested, setpoints.muscle, features is not None) is None:
                self._enter(requested, setpoints.muscle, theta)
            else:
                rejected = 1.0
        phase = self._phase

        loop = _OPEN_LOOP
        case_code = LINEARIZER_INACTIVE
        lam_out = None
        stage1 = stage2 = 0.0
        if phase in _CLOSED_LOOP:
            if not self._loop_active:
                stage1, stage2 = self._ramp_in(theta, lam, lam_valid)
            if self._loop_active:
                loop, case_code, lam_out = self._loop(
                    phase, setpoints, theta, theta_dot, lam, lam_valid
                )
                stage1 = stage2 = 2.0
        elif phase is PipelinePhase.REST:
            dv = self._config.transition_dv_per_tick
            if v[0] != 0.0:
                v[0] = _toward(v[0], 0.0, dv)
                stage1 = 1.0
            if v[1] != 0.0:
                v[1] = _toward(v[1], 0.0, dv)
                stage2 = 1.0
        else:
            stages = self._procedure(
                phase, lam, lam_valid, (feat1, feat2), (fvalid1, fvalid2), features is not None
            )
            stage1, stage2 = float(stages[0]), float(stages[1])

        # Charge map (control_core.stimulation): v → pulse, before the guard.
        v1, v2 = v
        p1 = self._maps[0].pulse(v1)
        p2 = self._maps[1].pulse(v2)
        i1 = p1.current_mA
        w1 = p1.pulse_width_us
        i2 = p2.current_mA
        w2 = p2.pulse_width_us

        if lam_out is None:
            held1 = held2 = low1 = low2 = high1 = high2 = 0.0
            r1 = r2 = g1 = g2 = 0.0
            out = self._proc_out
            m = self._proc_muscle
            if out is not None and out.r_lambda is not None and m is not None:
                if m == 0:
                    r1, g1 = out.r_lambda, out.gain or 0.0
                else:
                    r2, g2 = out.r_lambda, out.gain or 0.0
            rd1, rd2 = r1, r2
            calibration = self._calibration_signals() if phase in _PROCEDURES else _NO_PROCEDURE
        else:
            o1, o2 = lam_out
            held1 = 1.0 if o1.held else 0.0
            held2 = 1.0 if o2.held else 0.0
            low1 = 1.0 if o1.saturated_low else 0.0
            low2 = 1.0 if o2.saturated_low else 0.0
            high1 = 1.0 if o1.saturated_high else 0.0
            high2 = 1.0 if o2.saturated_high else 0.0
            r1, r2, rd1, rd2 = loop[12], loop[13], loop[14], loop[15]
            g1, g2 = self._gains
            calibration = _NO_PROCEDURE

        record = {
            "t": float(measurement.t_s),
            "tick": float(k),
            "phase": PHASE_CODES[phase],
            "phase_requested": PHASE_CODES[requested],
            "phase_rejected": rejected,
            "stage1": stage1,
            "stage2": stage2,
            "closed_loop": 0.0 if lam_out is None else 1.0,
            "blend": loop[0],
            "theta": theta,
            "theta_dot": theta_dot,
            "angle_valid": angle_valid,
            "theta_ref": setpoints.theta_ref,
            "theta_nom": loop[1],
            "theta_ref_filtered": loop[2],
            "angle_error": loop[3],
            "Td_source": loop[4],
            "Td": loop[5],
            "T_est": loop[6],
            "Tcc_d": loop[7],
            "Tcc_est": loop[8],
            "theta_pred": loop[9],
            "T1_min": loop[10],
            "T2_min": loop[11],
            "lambda_hat1": lam1,
            "lambda_hat2": lam2,
            "lambda_valid1": 1.0 if valid1 else 0.0,
            "lambda_valid2": 1.0 if valid2 else 0.0,
            "feature1": feat1,
            "feature2": feat2,
            "lambda_invalid_count1": float(invalid[0]),
            "lambda_invalid_count2": float(invalid[1]),
            "r_lambda1": r1,
            "r_lambda2": r2,
            "r_lambda1_demand": rd1,
            "r_lambda2_demand": rd2,
            "linearizer_case": case_code,
            "lin_lower1": loop[16],
            "lin_upper1": loop[17],
            "lin_lower2": loop[18],
            "lin_upper2": loop[19],
            "lin_feasible": loop[20],
            "lambda_gain1": g1,
            "lambda_gain2": g2,
            "lambda_held1": held1,
            "lambda_held2": held2,
            "lambda_sat_low1": low1,
            "lambda_sat_low2": low2,
            "lambda_sat_high1": high1,
            "lambda_sat_high2": high2,
            "transition_limited1": loop[21],
            "transition_limited2": loop[22],
            "v1": v1,
            "v2": v2,
            "current_mA1": i1,
            "current_mA2": i2,
            "pulse_width_us1": w1,
            "pulse_width_us2": w2,
            "charge_nC1": i1 * w1,
            "charge_nC2": i2 * w2,
            "calibration_muscle": calibration[0],
            "calibration_step": calibration[1],
            "calibration_progress": calibration[2],
            "calibration_iteration": calibration[3],
            "calibration_done": calibration[4],
            "calibration_failed": calibration[5],
        }
        return StepResult(Commands((p1, p2), (v1, v2)), record, phase)

    def _estimate(self, i: int, frame: object) -> tuple[float, bool, float, bool]:
        """Raw mode: λ̂, its validity, the feature [V] and its validity (control_core.emg)."""
        est = self._emg[i].step(frame)  # type: ignore[arg-type]
        if not est.valid:
            return 0.0, False, 0.0, False
        if not self._calibrated[i]:
            return 0.0, False, est.feature, True
        return est.lambda_hat, True, est.feature, True

    def _ramp_in(
        self, theta: float, lam: tuple[float, float], lam_valid: tuple[bool, bool]
    ) -> tuple[float, float]:
        """Closed-loop entry: ramp both muscles into [v_min, v_max], then hand over."""
        dv = self._config.transition_dv_per_tick
        stages = [0.0, 0.0]
        for i, m in enumerate(self._config.muscles):
            target = min(max(self._v[i], m.v_min), m.v_max)
            if abs(self._v[i] - target) > _RAMP_EPS:
                self._v[i] = _toward(self._v[i], target, dv)
                stages[i] = 1.0
        if stages == [0.0, 0.0]:
            self._handover(theta, lam, lam_valid)
        return stages[0], stages[1]

    def _calibration_signals(self) -> tuple[float, float, float, float, float, float]:
        """calibration_muscle, _step, _progress, _iteration, _done, _failed for the record."""
        out = self._proc_out
        m = self._proc_muscle
        return (
            0.0 if m is None else float(m + 1),
            0.0 if out is None else CALIBRATION_STEP_CODES.get(out.phase, 0.0),
            min(self._proc_ticks / self._proc_total, 1.0),
            0.0 if out is None else float(out.iteration),
            1.0 if self._proc_done else 0.0,
            1.0 if self._proc_failed else 0.0,
        )

    # -- phase switching ---------------------------------------------------------------------

    def _refusal(self, phase: PipelinePhase, muscle: int | None, feature_level: bool) -> str | None:
        """Why a requested phase cannot start (None: it can). A refused request leaves the
        pipeline in its phase and sets ``phase_rejected``; it is retried every tick."""
        cfg = self._config
        if phase is PipelinePhase.ANGLE_CONTROL or phase is PipelinePhase.TORQUE_CONTROL:
            missing = [i + 1 for i, p in enumerate(self._lambda_params) if p is None]
            if missing:
                return f"λ-gain of muscle {missing} not set: tune or load it first"
            uncalibrated = [i + 1 for i, ok in enumerate(self._calibrated) if not ok]
            if uncalibrated and not feature_level:
                return f"eEMG of muscle {uncalibrated} not calibrated: no λ̂ to control"
        if phase is PipelinePhase.LAMBDA_GAIN_TUNING:
            for i in (0, 1) if muscle is None else (muscle - 1,):
                if cfg.muscles[i].recruitment_curve is None:
                    return f"no recruitment curve for muscle {i + 1}: calibrate it first"
        return None

    def _enter(self, phase: PipelinePhase, muscle: int | None, theta: float) -> None:
        request = (phase, muscle if phase in _PROCEDURES else None)
        was_loop = self._loop_active and self._phase in _CLOSED_LOOP
        self._request = request
        self._phase = phase
        self._queue = []
        self._proc_out = None
        self._machine = None
        self._proc_muscle = None
        self._proc_done = self._proc_failed = self._proc_closing = False
        self._proc_ticks = 0
        self._proc_total = 1
        if phase in _CLOSED_LOOP:
            if was_loop:
                # Angle <-> torque: the λ-loops and the linearizer keep running; blend the
                # torque demands from the last applied ones.
                self._Td_start, self._Tcc_start = self._last_Td, self._last_Tcc
                self._blend_n = 0
                self._slew_limiting = True
                if phase is PipelinePhase.ANGLE_CONTROL:
                    self._angle.reset(theta, torque0=self._last_Td)
            else:
                self._loop_active = False
            return
        self._loop_active = False
        if phase in _PROCEDURES:
            self._queue = [0, 1] if muscle is None else [muscle - 1]

    def _handover(
        self, theta: float, lam: tuple[float, float], lam_valid: tuple[bool, bool]
    ) -> None:
        """Bumpless start of the closed loop from the measured state (module docstring)."""
        lin = self._linearizer
        x1, x2 = (max(lam[i] if lam_valid[i] else self._last_lambda[i], 0.0) for i in (0, 1))
        # The muscles have been at about this recruitment for a while: sigma = lambda.
        lin.reset(lam=(x1, x2), sigma=(x1, x2))
        for i in (0, 1):
            self._controllers[i].reset(self._v[i])
        T1 = lin.muscle1.torque(theta)
        T2 = lin.muscle2.torque(theta)
        lin.reset(lam=(x1, x2), sigma=(x1, x2), torque=T1 + T2)
        self._Td_start = T1 + T2
        self._Tcc_start = max(min(T1, -T2), 0.0)
        self._angle.reset(theta, torque0=T1 + T2)
        self._achieved = None
        self._blend_n = 0
        self._slew_limiting = True
        self._loop_active = True

    # -- closed loop ---------------------------------------------------------------------------

    def _loop(
        self,
        phase: PipelinePhase,
        setpoints: Setpoints,
        theta: float,
        theta_dot: float,
        lam: tuple[float, float],
        lam_valid: tuple[bool, bool],
    ) -> tuple[tuple[float, ...], float, tuple]:
        """Sec. V → Sec. IV → λ-control for one tick; returns the record's loop signals."""
        blend_ticks = self._config.blend_ticks
        self._blend_n += 1
        if self._blend_n >= blend_ticks:
            alpha = 1.0
        else:
            # Smoothstep 3x² − 2x³: no kink at either end, which the two-step inversion
            # (eq. 11, a second difference of the demand) would turn into a jump of r_λ.
            x = self._blend_n / blend_ticks
            alpha = x * x * (3.0 - 2.0 * x)
        if phase is PipelinePhase.ANGLE_CONTROL:
            ang: AngleControlOutput = self._angle.step(setpoints.theta_ref, theta, self._achieved)
            Td_src = ang.Td
            nom, w, err = ang.theta_nom, ang.theta_ref_filtered, ang.error
        else:
            Td_src = setpoints.Td
            nom = w = err = 0.0
        if alpha < 1.0:
            Td = self._Td_start + alpha * (Td_src - self._Td_start)
            Tcc = self._Tcc_start + alpha * (setpoints.Tcc_d - self._Tcc_start)
        else:
            Td, Tcc = Td_src, setpoints.Tcc_d
        lin: LinearizerOutput = self._linearizer.step(Td, Tcc, theta, theta_dot)
        self._achieved = lin.T_achievable
        self._last_Td, self._last_Tcc = Td, Tcc
        c1, c2 = self._controllers
        o1 = c1.step(lin.r1, lam[0], lam_valid[0])
        o2 = c2.step(lin.r2, lam[1], lam_valid[1])
        v1, v2 = o1.v, o2.v
        limited1 = limited2 = 0.0
        if alpha < 1.0 or self._slew_limiting:
            # Transition: the slew of the ramps also bounds the λ-loops, during the blend and
            # after it until a tick needs no limit (so its release is no jump either). The
            # controller state follows the limited v (back-calculation: no wind-up).
            dv = self._config.transition_dv_per_tick
            old1, old2 = self._v
            if abs(v1 - old1) > dv:
                v1 = old1 + math.copysign(dv, v1 - old1)
                c1.reset(v1)
                limited1 = 1.0
            if abs(v2 - old2) > dv:
                v2 = old2 + math.copysign(dv, v2 - old2)
                c2.reset(v2)
                limited2 = 1.0
        self._v[0], self._v[1] = v1, v2
        self._slew_limiting = alpha < 1.0 or limited1 == 1.0 or limited2 == 1.0
        signals = (
            alpha,
            nom,
            w,
            err,
            Td_src,
            Td,
            lin.T_achievable,
            Tcc,
            lin.Tcc_predicted,
            lin.theta_predicted,
            lin.T1_min,
            lin.T2_min,
            lin.r1,
            lin.r2,
            lin.r1_demand,
            lin.r2_demand,
            float(lin.lower1),
            float(lin.upper1),
            float(lin.lower2),
            float(lin.upper2),
            float(lin.feasible),
            limited1,
            limited2,
        )
        return signals, LINEARIZER_CASE_CODES[lin.case], (o1, o2)

    # -- calibration and tuning ----------------------------------------------------------------

    def _procedure(
        self,
        phase: PipelinePhase,
        lam: tuple[float, float],
        lam_valid: tuple[bool, bool],
        feat: tuple[float, float],
        feat_valid: tuple[bool, bool],
        feature_level: bool,
    ) -> list[Stage]:
        """Calibration / tuning of the addressed muscle(s), the other at rest (module docstring)."""
        dv = self._config.transition_dv_per_tick
        stage = [Stage.IDLE, Stage.IDLE]
        if self._proc_closing:  # the procedure that ended last tick releases its muscle
            self._proc_closing = False
            self._proc_muscle = None
        while self._proc_muscle is None and self._queue:
            self._start_procedure(phase, self._queue.pop(0))
        if self._proc_muscle is None and not self._queue:
            self._proc_done = True
        m = self._proc_muscle
        for j in (0, 1):
            if j != m and self._v[j] != 0.0:
                self._v[j] = _toward(self._v[j], 0.0, dv)
                stage[j] = Stage.RAMP
        if m is None:
            return stage
        if self._machine is None:
            other = 1 - m
            if abs(self._v[m] - self._proc_start_v) > _RAMP_EPS or self._v[other] != 0.0:
                self._v[m] = _toward(self._v[m], self._proc_start_v, dv)
                stage[m] = Stage.RAMP
                return stage
            self._machine = self._make_machine(phase, m)
        if isinstance(self._machine, LambdaRangeCalibration):
            out = self._machine.step(feat[m] if feat_valid[m] else None, feat_valid[m])
        else:
            out = self._machine.step(lam[m] if lam_valid[m] else None, lam_valid[m])
        self._proc_out = out
        self._proc_ticks += 1
        if not out.done:
            self._v[m] = out.v
            stage[m] = Stage.ACTIVE
            return stage
        self._finish_procedure(m, out, feature_level=feature_level)
        self._v[m] = _toward(self._v[m], 0.0, dv)  # ramp out instead of the machine's v = 0
        stage[m] = Stage.RAMP
        return stage

    def _start_procedure(self, phase: PipelinePhase, m: int) -> None:
        """Select muscle m (index) for the procedure; the pole placement needs no ticks."""
        cfg = self._config.muscles[m]
        self._proc_muscle = m
        self._proc_ticks = 0
        if phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION:
            self._proc_start_v = cfg.lambda_range.schedule(0)[0]
            self._proc_total = cfg.lambda_range.total_ticks + 1
            return
        tuning = cfg.gain_tuning
        curve = cfg.recruitment_curve
        pole = self._plant.b(m + 1) if tuning.pole is None else tuning.pole
        try:
            if curve is None:
                raise ParameterError("recruitment_curve", "not calibrated")
            design = design_gain_from_curve(
                curve,
                lambda_operating=tuning.lambda_operating * curve.lambda_max,
                pole=pole,
                robust=tuning.robust,
                period_s=self._plant.Ta,
            )
            params = None
            if tuning.iterative:
                v0 = min(max(curve.inverse(tuning.lambda_low), cfg.v_min), cfg.v_max)
                params = LambdaGainTuningParams(
                    initial_gain=design.gain,
                    target_pole=pole,
                    lambda_low=tuning.lambda_low,
                    lambda_high=tuning.lambda_high,
                    ticks_per_level=tuning.ticks_per_level,
                    max_iterations=tuning.max_iterations,
                    pole_tolerance=tuning.pole_tolerance,
                    gain_max=max(tuning.gain_max, design.gain),
                    v_min=cfg.v_min,
                    v_max=cfg.v_max,
                    v0=v0,
                )
        except ParameterError as error:
            failure = CalibrationFailure("lambda_gain_design", "design", str(error), {})
            self._store(m, gain_design=None, gain_tuning=None, gain_failure=failure)
            self._proc_failed = True
            self._proc_muscle = None
            return
        self._store(m, gain_design=design, gain_tuning=None, gain_failure=None)
        if params is None:
            self._apply(m, gain=design.gain)
            self._proc_muscle = None
            return
        self._tuning_params = params
        self._proc_start_v = params.v0 if params.v0 is not None else cfg.v_min
        self._proc_total = params.ticks_per_iteration * params.max_iterations

    def _make_machine(
        self, phase: PipelinePhase, m: int
    ) -> LambdaRangeCalibration | LambdaGainTuning:
        if phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION:
            return LambdaRangeCalibration(self._config.muscles[m].lambda_range)
        assert self._tuning_params is not None
        return LambdaGainTuning(self._tuning_params)

    def _finish_procedure(self, m: int, out: CalibrationOutput, *, feature_level: bool) -> None:
        self._machine = None
        self._proc_closing = True  # the record of this tick still names the muscle
        self._proc_done = not self._queue
        result = out.result
        if isinstance(result, LambdaRangeResult):
            self._store(
                m,
                lambda_range=result,
                lambda_range_feature_level=feature_level,
                lambda_range_failure=None,
            )
            self._apply(m, calibration=result, feature_level=feature_level)
        elif isinstance(result, LambdaGainTuningResult):
            self._store(m, gain_tuning=result, gain_failure=None)
            self._apply(m, gain=result.gain)
        else:
            self._proc_failed = True
            if self._phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION:
                self._store(m, lambda_range=None, lambda_range_failure=out.failure)
            else:
                self._store(m, gain_tuning=None, gain_failure=out.failure)

    def _apply(
        self,
        m: int,
        *,
        calibration: LambdaRangeResult | None = None,
        feature_level: bool = False,
        gain: float | None = None,
    ) -> None:
        if not self._config.apply_results:
            return
        config = self._config
        if calibration is not None:
            config = config.with_calibration(m + 1, calibration, feature_level=feature_level)
        if gain is not None:
            config = config.with_lambda_gain(m + 1, gain)
        self.reconfigure(config)


_PROCEDURES = frozenset({PipelinePhase.LAMBDA_RANGE_CALIBRATION, PipelinePhase.LAMBDA_GAIN_TUNING})
_CLOSED_LOOP = frozenset({PipelinePhase.ANGLE_CONTROL, PipelinePhase.TORQUE_CONTROL})
