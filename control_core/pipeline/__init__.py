"""One control tick: eEMG → joint-angle controller → linearizer → λ-controllers → charge map.

docs/architecture.md is the data flow this module implements; the blocks are the paper's (Klauer et
al., Sec. III–V) and the λ-control layer beneath them (docs/control-core.md):

    eEMG frame_i       → λ̂_i                           control_core.emg (§5)
    θ_ref              → Td          (Sec. V, eq. 24)   control_core.joint_angle   [angle control]
    (Td, Tcc_d, θ, θ̇)  → r_λi        (Sec. IV, eqs. 10, 11, 22, 23)  control_core.linearizing
    (r_λi, λ̂_i)        → v_i         (§5, clamped integral law)      control_core.lambda_control
    v_i                → (current_mA, pulse_width_us)_i              control_core.stimulation

:meth:`ControlPipeline.step` returns the commands *before* the safety guard (docs/safety.md: the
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
* **REST**: both muscles ramp down to v = 0 (no pulses) — arming starts at zero (docs/safety.md)
  and a resting subject gets no stimulation. Stimulation is ramped down, never cut.
* **λ-range calibration**
  (:class:`~control_core.lambda_range_calibration.LambdaRangeCalibration`, open-loop ramp):
  the other muscle ramps to 0, the addressed muscle ramps to the procedure's first intensity
  v_baseline; the procedure starts once both are there. When it ends (the machine
  would command v = 0 at once) the muscle ramps to 0 instead. ``Setpoints.muscle = None`` runs
  muscle 1, then muscle 2.
* **λ-gain tuning**: pole placement kg = (1 − p)/rc′(v_op) on the calibrated curve
  (:func:`~control_core.gain_tuning.design_gain_from_curve`), target pole p = the plant's b_i
  by default, so that the closed λ-loop is the first-order muscle model of eq. (7) the
  linearizer inverts. Optionally the iterative step tests of
  :class:`~control_core.gain_tuning.LambdaGainTuning`, started bumplessly at the feed-forward
  v0 = rc⁻¹(λ_low) after a transition ramp to it.
* **Angle / torque control** (closed loop). Entering from an open-loop phase, both muscles
  first ramp to v_min (the λ-controllers' floor, docs/control-core.md: pulses, hence M-waves, stay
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
* **Identification** (closed λ-loops, open-loop arm): the λ-controllers follow the r_λi of
  the setpoints (control_core.identification.excitation), without linearizer or angle
  controller; entered like angle control (ramp to v_min, hand-over, r_λi blended in from λ̂_i)
  and left like an open-loop phase (the linearizer's model restarts from λ̂ afterwards).

Per-subject values (λ-range calibration, recruitment curve, λ-gain) live in
:class:`PipelineConfig`; ``with_calibration`` / ``with_lambda_gain`` return a new config, and
:attr:`ControlPipeline.results` holds what the procedures of this session found. With
``apply_results`` (default) a successful procedure also updates the pipeline's own config at
once, so that the following phases use it; the runner stores ``results`` per subject and muscle
and starts the next session from ``results.apply_to(config)``.

Feature-level mode: when ``Measurement.lambda_features`` is given, λ̂_i is that value (None or
non-finite = invalid) and no eEMG processing runs; the calibration then sees λ̂ as its
feature, and its result is applied in λ̂ units (``feature_level=True``).

λ̂ invalid: the λ-controller holds v (docs/control-core.md) and the record counts the consecutive
invalid measurements (missing or bad frame, None feature) after delivered pulses
(``lambda_invalid_count_i``; ticks without a pulse neither count nor reset it), so that the
supervisor can fault after N (docs/safety.md, invariant 3). In raw mode an uncalibrated muscle
has no λ̂ (``lambda_valid_i`` = 0) but is no sensor fault; closed loop is refused then. An
invalid angle holds the last valid θ, θ̇ and is flagged (``angle_valid``) for the supervisor.
A refused phase request (no λ-gain, no curve for tuning, no eEMG calibration in raw mode)
leaves the phase unchanged and sets ``phase_rejected``; it is retried every tick.
"""

from control_core.pipeline.config import (
    CALIBRATION_STEP_CODES,
    DEFAULT_BLEND_TICKS,
    DEFAULT_TRANSITION_DV_PER_TICK,
    LINEARIZER_CASE_CODES,
    LINEARIZER_INACTIVE,
    PHASE_CODES,
    GainTuningProcedure,
    MuscleConfig,
    PipelineConfig,
    PipelinePhase,
    Setpoints,
    Stage,
)
from control_core.pipeline.controller import (
    ControlPipeline,
)
from control_core.pipeline.records import (
    RECORD_FIELDS,
    Commands,
    MuscleResults,
    PipelineResults,
    StepResult,
)

__all__ = [
    "CALIBRATION_STEP_CODES",
    "DEFAULT_BLEND_TICKS",
    "DEFAULT_TRANSITION_DV_PER_TICK",
    "LINEARIZER_CASE_CODES",
    "LINEARIZER_INACTIVE",
    "PHASE_CODES",
    "RECORD_FIELDS",
    "Commands",
    "ControlPipeline",
    "GainTuningProcedure",
    "MuscleConfig",
    "MuscleResults",
    "PipelineConfig",
    "PipelinePhase",
    "PipelineResults",
    "Setpoints",
    "Stage",
    "StepResult",
]
