"""The control pipeline itself: one tick (package docstring)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

from control_core.calibration import CalibrationFailure, CalibrationOutput
from control_core.emg import EmgCalibration, EmgEstimator
from control_core.errors import ParameterError
from control_core.fitting import FitRequest
from control_core.gain_tuning import (
    LambdaGainTuning,
    LambdaGainTuningParams,
    LambdaGainTuningResult,
    design_gain_from_curve,
)
from control_core.joint_angle import AngleControlOutput, JointAngleController, make_angle_controller
from control_core.lambda_control import (
    LambdaController,
    LambdaControllerParams,
    LambdaControlOutput,
)
from control_core.lambda_range_calibration import LambdaRangeCalibration, LambdaRangeResult
from control_core.linearizing import (
    LinearizerOutput,
    LinearizingController,
)
from control_core.pipeline.config import (
    _RAMP_EPS,
    CALIBRATION_STEP_CODES,
    LINEARIZER_CASE_CODES,
    LINEARIZER_INACTIVE,
    PHASE_CODES,
    PipelineConfig,
    PipelinePhase,
    Setpoints,
    Stage,
)
from control_core.pipeline.records import (
    Commands,
    MuscleResults,
    PipelineResults,
    StepResult,
)
from control_core.signals import Measurement

APPLIED_LAMBDA_RANGE = "lambda_range"
"""``take_applied_results``: a λ-range calibration (λ-range and recruitment curve) applied."""
APPLIED_LAMBDA_GAIN = "lambda_gain"
"""``take_applied_results``: a λ-gain (designed or tuned) applied."""


class _LoopSignals(NamedTuple):
    """The closed-loop signals of one tick, named as in the record (zero outside closed loop)."""

    blend: float = 0.0
    theta_nom: float = 0.0
    theta_ref_filtered: float = 0.0
    angle_error: float = 0.0
    Td_source: float = 0.0
    Td: float = 0.0
    T_est: float = 0.0
    Tcc_d: float = 0.0
    Tcc_est: float = 0.0
    theta_pred: float = 0.0
    T1_min: float = 0.0
    T2_min: float = 0.0
    r_lambda1: float = 0.0
    r_lambda2: float = 0.0
    r_lambda1_demand: float = 0.0
    r_lambda2_demand: float = 0.0
    lin_lower1: float = 0.0
    lin_upper1: float = 0.0
    lin_lower2: float = 0.0
    lin_upper2: float = 0.0
    lin_feasible: float = 0.0
    transition_limited1: float = 0.0
    transition_limited2: float = 0.0


class _ProcedureSignals(NamedTuple):
    """The calibration and tuning signals of one tick (zero outside a procedure)."""

    muscle: float = 0.0
    step: float = 0.0
    progress: float = 0.0
    iteration: float = 0.0
    done: float = 0.0
    failed: float = 0.0


_OPEN_LOOP = _LoopSignals()
_NO_PROCEDURE = _ProcedureSignals()


def _toward(v: float, target: float, dv: float) -> float:
    """One transition-ramp step of v towards target, at most dv."""
    if v < target - dv:
        return v + dv
    if v > target + dv:
        return v - dv
    return target


class ControlPipeline:
    """One tick per :meth:`step`; pure, deterministic, no I/O or clock.

    State: the phase and its procedure, the intensities v_i of the last tick, the λ-controllers,
    the linearizer's internal muscle model, the joint-angle controller, the eEMG estimators and
    the consecutive-invalid counters.

    Fits (``control_core.fitting``): by default a procedure's analysis runs inside the step
    that completes its data. With ``defer_fits`` it does not: that step issues a
    :class:`~control_core.fitting.FitRequest` (:meth:`take_fit_request`), the procedure waits
    (its muscle ramps to the machine's waiting v) and the caller hands the value back at a
    later tick boundary (:meth:`complete_fit`), having computed it wherever it likes.
    """

    def __init__(self, config: PipelineConfig, *, defer_fits: bool = False) -> None:
        if not isinstance(config, PipelineConfig):
            raise ParameterError("config", "must be a PipelineConfig")
        self._config = config
        self._defer_fits = defer_fits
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
        self._r_start = (0.0, 0.0)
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
        self._awaited: FitRequest | None = None
        """The fit request the running procedure waits for."""
        self._issued: FitRequest | None = None
        """A fit request issued by the last step and not yet taken."""
        self._applied: list[tuple[int, str]] = []
        """(muscle, procedure) of the results applied since :meth:`take_applied_results`."""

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

    def take_fit_request(self) -> FitRequest | None:
        """The fit request the last step issued (``defer_fits``), once; None if none."""
        request, self._issued = self._issued, None
        return request

    def take_applied_results(self) -> tuple[tuple[int, str], ...]:
        """The (muscle 1|2, procedure) results applied to the configuration since the last
        call (procedure ``lambda_range`` or ``lambda_gain``): a caller stores them now."""
        if not self._applied:
            return ()
        applied = tuple(self._applied)
        self._applied.clear()
        return applied

    def complete_fit(self, request: FitRequest, value: object) -> bool:
        """Hand back ``request``'s value, at a tick boundary; the procedure that waits for it
        goes on at the next step. False (and nothing changes) if no procedure waits for
        this request any more (its phase ended meanwhile)."""
        machine = self._machine
        if machine is None or request is not self._awaited:
            return False
        self._awaited = None
        # The value is what the request's own function returned, of the type its machine takes.
        machine.complete(request, value)  # type: ignore[arg-type]
        return True

    def _store(self, i: int, **changes: object) -> None:
        self._results[i] = replace(self._results[i], **changes)  # type: ignore[arg-type]

    # -- one tick ---------------------------------------------------------------------------

    def step(self, measurement: Measurement, setpoints: Setpoints) -> StepResult:
        """One tick: measurement and setpoints in, commands and record out.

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

        # λ̂_i: feature-level λ̂ given directly, or the eEMG frame.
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
            r1, r2 = loop.r_lambda1, loop.r_lambda2
            rd1, rd2 = loop.r_lambda1_demand, loop.r_lambda2_demand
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
            "blend": loop.blend,
            "theta": theta,
            "theta_dot": theta_dot,
            "angle_valid": angle_valid,
            "theta_ref": setpoints.theta_ref,
            "theta_nom": loop.theta_nom,
            "theta_ref_filtered": loop.theta_ref_filtered,
            "angle_error": loop.angle_error,
            "Td_source": loop.Td_source,
            "Td": loop.Td,
            "T_est": loop.T_est,
            "Tcc_d": loop.Tcc_d,
            "Tcc_est": loop.Tcc_est,
            "theta_pred": loop.theta_pred,
            "T1_min": loop.T1_min,
            "T2_min": loop.T2_min,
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
            "lin_lower1": loop.lin_lower1,
            "lin_upper1": loop.lin_upper1,
            "lin_lower2": loop.lin_lower2,
            "lin_upper2": loop.lin_upper2,
            "lin_feasible": loop.lin_feasible,
            "lambda_gain1": g1,
            "lambda_gain2": g2,
            "lambda_held1": held1,
            "lambda_held2": held2,
            "lambda_sat_low1": low1,
            "lambda_sat_low2": low2,
            "lambda_sat_high1": high1,
            "lambda_sat_high2": high2,
            "transition_limited1": loop.transition_limited1,
            "transition_limited2": loop.transition_limited2,
            "v1": v1,
            "v2": v2,
            "current_mA1": i1,
            "current_mA2": i2,
            "pulse_width_us1": w1,
            "pulse_width_us2": w2,
            "charge_nC1": i1 * w1,
            "charge_nC2": i2 * w2,
            "calibration_muscle": calibration.muscle,
            "calibration_step": calibration.step,
            "calibration_progress": calibration.progress,
            "calibration_iteration": calibration.iteration,
            "calibration_done": calibration.done,
            "calibration_failed": calibration.failed,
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

    def _calibration_signals(self) -> _ProcedureSignals:
        """calibration_muscle, _step, _progress, _iteration, _done, _failed for the record."""
        out = self._proc_out
        m = self._proc_muscle
        return _ProcedureSignals(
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
        if phase in _CLOSED_LOOP:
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
        # Only angle <-> torque control keeps the loop running: the linearizer's muscle model
        # (eqs. 7-8) does not follow the r_λ of an identification, so it restarts from λ̂.
        was_loop = self._loop_active and self._phase in _LINEARIZED and phase in _LINEARIZED
        self._request = request
        self._phase = phase
        self._queue = []
        self._proc_out = None
        self._machine = None
        self._awaited = self._issued = None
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
        self._r_start = (x1, x2)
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
    ) -> tuple[_LoopSignals, float, tuple[LambdaControlOutput, LambdaControlOutput]]:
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
        lin: LinearizerOutput | None = None
        if phase is PipelinePhase.IDENTIFICATION:
            # The excitation's r_λi, blended in from the λ̂_i found at the hand-over.
            start1, start2 = self._r_start
            r1 = start1 + alpha * (setpoints.r_lambda1 - start1)
            r2 = start2 + alpha * (setpoints.r_lambda2 - start2)
            nom = w = err = Td_src = Td = Tcc = 0.0
        else:
            if phase is PipelinePhase.ANGLE_CONTROL:
                ang: AngleControlOutput = self._angle.step(
                    setpoints.theta_ref, theta, self._achieved
                )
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
            lin = self._linearizer.step(Td, Tcc, theta, theta_dot)
            self._achieved = lin.T_achievable
            self._last_Td, self._last_Tcc = Td, Tcc
            r1, r2 = lin.r1, lin.r2
        c1, c2 = self._controllers
        o1 = c1.step(r1, lam[0], lam_valid[0])
        o2 = c2.step(r2, lam[1], lam_valid[1])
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
        if lin is None:
            signals = _LoopSignals(
                blend=alpha,
                r_lambda1=r1,
                r_lambda2=r2,
                r_lambda1_demand=r1,
                r_lambda2_demand=r2,
                transition_limited1=limited1,
                transition_limited2=limited2,
            )
            return signals, LINEARIZER_INACTIVE, (o1, o2)
        signals = _LoopSignals(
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
        if out.fit_request is not None:
            self._awaited = self._issued = out.fit_request
        if not out.done:
            # While the fit runs, no jump to the machine's waiting v: ramp to it.
            self._v[m] = _toward(self._v[m], out.v, dv) if out.waiting else out.v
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
        defer = self._defer_fits
        if phase is PipelinePhase.LAMBDA_RANGE_CALIBRATION:
            return LambdaRangeCalibration(self._config.muscles[m].lambda_range, defer_fit=defer)
        assert self._tuning_params is not None
        return LambdaGainTuning(self._tuning_params, defer_fit=defer)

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
            self._applied.append((m + 1, APPLIED_LAMBDA_RANGE))
        if gain is not None:
            config = config.with_lambda_gain(m + 1, gain)
            self._applied.append((m + 1, APPLIED_LAMBDA_GAIN))
        self.reconfigure(config)


_PROCEDURES = frozenset({PipelinePhase.LAMBDA_RANGE_CALIBRATION, PipelinePhase.LAMBDA_GAIN_TUNING})
_LINEARIZED = frozenset({PipelinePhase.ANGLE_CONTROL, PipelinePhase.TORQUE_CONTROL})
"""The closed-loop phases whose r_λi the linearizer computes (Sec. IV)."""
_CLOSED_LOOP = _LINEARIZED | {PipelinePhase.IDENTIFICATION}
