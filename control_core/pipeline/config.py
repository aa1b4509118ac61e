"""Phases, setpoints and the frozen configuration of the control pipeline (package docstring)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum, StrEnum

from control_core.calibration import Phase
from control_core.emg import EmgCalibration, EmgParams
from control_core.errors import ParameterError
from control_core.lambda_control import (
    DEFAULT_V_MAX,
    DEFAULT_V_MIN,
    LambdaControllerParams,
)
from control_core.lambda_range_calibration import LambdaRangeParams, LambdaRangeResult
from control_core.linearizing import (
    LinearizerCase,
    LinearizerOptions,
)
from control_core.parameters import PRESETS, ParameterSet
from control_core.recruitment import RecruitmentCurve
from control_core.stimulation import ChargeMap
from control_core.validation import finite, reject_unknown

DEFAULT_TRANSITION_DV_PER_TICK = 0.02
"""Slew of the transition ramps [v per tick]: 200 nC per tick on the default charge map (20 mA ×
0–500 µs), v_min = 0.1 reached from rest in 5 ticks (0.18 s), full intensity ramped out in 50
ticks (1.8 s). Below the calibration's own ramp-down slope (0.035 per tick)."""

DEFAULT_BLEND_TICKS = 28
"""Ticks over which Td and Tcc_d are blended in on entering closed loop: about 1 s (28 Ta)."""

_RAMP_EPS = 1e-12
"""Intensities closer than this count as equal (ramp arrival)."""


def _muscle_index(muscle: object) -> int:
    if muscle not in (1, 2) or isinstance(muscle, bool):
        raise ParameterError("muscle", f"must be 1 (anterior) or 2 (posterior), got {muscle!r}")
    return 0 if muscle == 1 else 1


class PipelinePhase(StrEnum):
    """What the pipeline does this tick (module docstring, "Phases")."""

    LAMBDA_RANGE_CALIBRATION = "lambda_range_calibration"
    LAMBDA_GAIN_TUNING = "lambda_gain_tuning"
    ANGLE_CONTROL = "angle_control"
    TORQUE_CONTROL = "torque_control"
    REST = "rest"
    IDENTIFICATION = "identification"
    """The closed λ-loops follow the excitation's r_λi of the setpoints
    (control_core.identification.excitation): no linearizer, no angle controller."""


PHASE_CODES: dict[PipelinePhase, float] = {
    PipelinePhase.REST: 0.0,
    PipelinePhase.LAMBDA_RANGE_CALIBRATION: 1.0,
    PipelinePhase.LAMBDA_GAIN_TUNING: 2.0,
    PipelinePhase.ANGLE_CONTROL: 3.0,
    PipelinePhase.TORQUE_CONTROL: 4.0,
    PipelinePhase.IDENTIFICATION: 5.0,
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
    Phase.FITTING.value: 7.0,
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
        r_lambda1, r_lambda2: the λ references of an identification phase, in [0, 1] (the
            calibrated range of λ̂). Ignored by the other phases.
    """

    phase: PipelinePhase = PipelinePhase.REST
    theta_ref: float = 0.0
    Td: float = 0.0
    Tcc_d: float = 0.0
    muscle: int | None = None
    r_lambda1: float = 0.0
    r_lambda2: float = 0.0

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
                object.__setattr__(self, name, finite(name, value))
        if self.Tcc_d < 0.0:
            raise ParameterError("Tcc_d", f"co-contraction must be >= 0, got {self.Tcc_d:g}")
        for name in ("r_lambda1", "r_lambda2"):
            value = getattr(self, name)
            if type(value) is not float or not 0.0 <= value <= 1.0:
                value = finite(name, value)
                if not 0.0 <= value <= 1.0:
                    raise ParameterError(name, f"must lie in 0 .. 1, got {value:g}")
                object.__setattr__(self, name, value)
        if self.muscle is not None:
            _muscle_index(self.muscle)


@dataclass(frozen=True, slots=True)
class GainTuningProcedure:
    """How the λ-gain tuning phase designs kg for one muscle (docs/control-core.md).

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
            pole = finite("pole", self.pole)
            if not 0.0 <= pole < 1.0:
                raise ParameterError("pole", f"needs 0 <= pole < 1, got {pole:g}")
            object.__setattr__(self, "pole", pole)
        lam = finite("lambda_operating", self.lambda_operating)
        if not 0.0 < lam < 1.0:
            raise ParameterError("lambda_operating", f"needs 0 < lambda_operating < 1, got {lam:g}")
        for name in ("robust", "iterative"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(name, "must be true or false")
        low = finite("lambda_low", self.lambda_low)
        high = finite("lambda_high", self.lambda_high)
        if not 0.0 <= low < high <= 1.0:
            raise ParameterError("lambda_high", "needs 0 <= lambda_low < lambda_high <= 1")
        for name, minimum in (("ticks_per_level", 4), ("max_iterations", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ParameterError(name, f"must be an integer >= {minimum}, got {value!r}")
        tol = finite("pole_tolerance", self.pole_tolerance)
        if not 0.0 < tol < 1.0:
            raise ParameterError("pole_tolerance", f"needs 0 < pole_tolerance < 1, got {tol:g}")
        if finite("gain_max", self.gain_max) <= 0.0:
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
        v_min, v_max: clamp of the λ-controller (docs/control-core.md).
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
        dv = finite("transition_dv_per_tick", self.transition_dv_per_tick)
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
        reject_unknown(MuscleConfig.__dataclass_fields__, changes, what="MuscleConfig")
        updated = replace(self.muscles[i], **changes)  # type: ignore[arg-type]
        muscles = (updated, self.muscles[1]) if i == 0 else (self.muscles[0], updated)
        return replace(self, muscles=muscles)

    def with_calibration(
        self, muscle: int, result: LambdaRangeResult, *, feature_level: bool = False
    ) -> PipelineConfig:
        """Load a λ-range calibration: the eEMG range and the recruitment curve.

        From raw eEMG (default) the result's λ_base, λ_max [V] become the normalisation of λ̂
        (eEMG pipeline step 6) and its curve (normalised, λ_max = 1) the curve in λ̂ units. With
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
