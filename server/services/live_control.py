"""Live control of a running session: manual setpoints, λ-gain re-design, channel limits.

One service for every caller (the REST routes, later the clinician's UI). Each action is
checked here, then applied by the session's runtime at the next tick boundary (a command,
:mod:`server.runtime.commands`), then audited; a refused one changes nothing.

* **Setpoints** (:meth:`LiveControlService.set_setpoints`): hold the running angle control at
  a target angle (strictly inside the session's safe angle range) and co-contraction, reached
  along the angle controller's nominal response (``control_core.reference_shaping``), while
  the protocol waits where it is; or return to the protocol, which continues from there with
  the difference decaying along the same response. Needs a ``running`` session in angle
  control (409 otherwise).
* **Tuning** (:meth:`LiveControlService.tune`): kg = (1 − p)/rc′(v_op) for one muscle, by
  pole placement on its calibrated recruitment curve (``design_gain_from_curve``, at the
  muscle's tuning procedure's operating point), applied bumplessly (``Reconfigure``: the
  λ-controller keeps its v). ``save`` stores it as a new calibration version of the subject's
  muscle. Refused while a calibration or tuning procedure runs.
* **Limits** (:meth:`LiveControlService.set_limits`): new limits of one channel, the fields
  given replacing the current ones. Lowering applies at once; raising any field needs
  ``confirm`` (409 without it), and every change passes the supervisor's rules, including the
  refusal of limits under which the stimulator could never pulse.

Who: a clinician may do all three in any session; a researcher may set setpoints and tune
only in a session they created; nobody else (403). The limits route admits clinicians only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Any

from control_core.errors import ParameterError
from control_core.gain_tuning import LambdaGainDesign, design_gain_from_curve
from control_core.pipeline import PipelineConfig
from control_core.protocol import PROCEDURES
from server.db import repository
from server.db.models import SessionState, Subject, User
from server.json_values import json_ready
from server.security import PermissionDeniedError, Role
from server.services.actor import Actor
from server.services.audit_outbox import AuditRecord
from server.services.calibration import create_calibration
from server.services.errors import StateConflictError
from server.services.session_queries import get_session
from server.services.session_run import SessionRun
from server.services.sessions import OPEN_STATES, SessionService


@dataclass(frozen=True, slots=True)
class SetpointsView:
    """Where the session's setpoints come from after the change (``mode``: ``manual`` or
    ``protocol``), the held targets (None in protocol mode) and the safe angle range."""

    session_id: int
    mode: str
    theta_ref_rad: float | None
    Tcc_d: float | None
    safe_angle_range_rad: tuple[float, float]


@dataclass(frozen=True, slots=True)
class TuningView:
    """The λ-controller gain now applied to ``muscle`` and its design; the calibration
    version it was saved as (None: not saved)."""

    session_id: int
    muscle: int
    gain: float
    previous_gain: float | None
    pole: float
    time_constant_s: float
    slope: float
    v_operating: float
    lambda_operating: float
    calibration_version: int | None


@dataclass(frozen=True, slots=True)
class LimitsView:
    """The limits of ``channel`` now in force and the fields that were raised."""

    session_id: int
    channel: int
    limits: dict[str, float]
    raised: list[str]


class LiveControlService:
    """Setpoints, tuning and limits of the session running on this station (module docstring)."""

    def __init__(self, sessions: SessionService) -> None:
        self.sessions = sessions

    # -- setpoints -------------------------------------------------------------------------

    def set_setpoints(
        self,
        session_id: int,
        user: Actor,
        role: Role,
        *,
        manual: bool,
        theta_ref_rad: float | None = None,
        Tcc_d: float | None = None,
    ) -> SetpointsView:
        """Hold manual targets (``manual``; None keeps a value) or return to the protocol.

        The runtime checks the target at the tick boundary (``HoldSetpoints``): strictly
        inside the safe angle range, a finite co-contraction >= 0 (422 naming the field)."""
        run = self.sessions.run_of(session_id, SessionState.RUNNING)
        _authorise(run, user, role, "set the setpoints of")
        runtime = run.runtime
        low, high = runtime.supervisor.config.angle_range_rad
        if not manual and (theta_ref_rad is not None or Tcc_d is not None):
            field = "theta_ref_rad" if theta_ref_rad is not None else "Tcc_d"
            raise ParameterError(field, 'only with "mode": "manual"')
        with run.acting():
            if manual:
                future = runtime.hold_setpoints(theta_ref_rad, Tcc_d)
            else:
                future = runtime.return_to_protocol()
            self.sessions.command(future, refused="setpoints refused")
        override = runtime.setpoint_override
        holding = override.holding
        view = SetpointsView(
            session_id=session_id,
            mode="manual" if holding else "protocol",
            theta_ref_rad=override.theta_target if holding else None,
            Tcc_d=override.Tcc_target if holding else None,
            safe_angle_range_rad=(low, high),
        )
        self._audit("session.setpoints", session_id, user, asdict(view))
        return view

    # -- tuning ----------------------------------------------------------------------------

    def tune(
        self,
        session_id: int,
        user: Actor,
        role: Role,
        *,
        muscle: int,
        pole: float | None = None,
        time_constant_s: float | None = None,
        save: bool = False,
    ) -> TuningView:
        """Re-design ``muscle``'s λ-gain by pole placement (one of ``pole``,
        ``time_constant_s``) and apply it; ``save``: also as a new calibration version."""
        run = self.sessions.run_of(session_id, *OPEN_STATES)
        _authorise(run, user, role, "tune")
        pipeline = run.runtime.tick.pipeline
        if pipeline.phase in PROCEDURES:
            raise StateConflictError(
                f"session {session_id} runs {pipeline.phase.value}: tune after it ended"
            )
        config = pipeline.config
        muscle_config = config.muscle(muscle)
        curve = muscle_config.recruitment_curve
        if curve is None:
            raise StateConflictError(
                f"muscle {muscle} has no calibrated recruitment curve: run a λ-range "
                "calibration first"
            )
        procedure = muscle_config.gain_tuning
        design = design_gain_from_curve(
            curve,
            lambda_operating=procedure.lambda_operating,
            pole=pole,
            time_constant_s=time_constant_s,
            period_s=config.parameters.plant.Ta,
            robust=procedure.robust,
        )
        tuned = config.with_lambda_gain(muscle, design.gain)
        with run.acting():
            future = run.runtime.reconfigure(tuned, based_on=config)
            self.sessions.command(future, refused="tuning refused")
        version = self._save_gain(run, muscle, tuned, design, user) if save else None
        view = TuningView(
            session_id=session_id,
            muscle=muscle,
            gain=design.gain,
            previous_gain=muscle_config.lambda_gain,
            pole=design.pole,
            time_constant_s=design.time_constant_s,
            slope=design.slope,
            v_operating=design.v_operating,
            lambda_operating=design.lambda_operating,
            calibration_version=version,
        )
        self._audit("session.tuning", session_id, user, asdict(view))
        return view

    def _save_gain(
        self,
        run: SessionRun,
        muscle: int,
        tuned: PipelineConfig,
        design: LambdaGainDesign,
        user: Actor,
    ) -> int:
        """The active calibration of ``muscle`` with the tuned controller (and the curve it
        was designed on), as the subject's new calibration version; returns its number."""
        applied = tuned.muscle(muscle)
        name = run.muscles[muscle]
        with self.sessions.session_factory.begin() as db:
            row = get_session(db, run.session_id)
            subject = db.get_one(Subject, row.subject_id)
            active = repository.get_active_calibration(db, subject, name)
            if active is None:
                raise StateConflictError(
                    f"{name} of {subject.code!r} has no stored calibration to add the gain to "
                    "yet: try again once its λ-range calibration is stored"
                )
            values = {
                **active.values,
                "curve": json_ready(asdict(design.curve)),
                "controller": {
                    "gain": applied.lambda_gain,
                    "v_min": applied.v_min,
                    "v_max": applied.v_max,
                },
            }
            saved = create_calibration(
                db,
                subject=subject,
                muscle=name,
                values=values,
                quality=active.quality,
                raw_data={
                    "source_session_id": run.session_id,
                    "muscle_index": muscle,
                    "gain_design": json_ready(design.to_dict()),
                },
                actor=db.get_one(User, user.id),
            )
            return saved.version

    # -- limits ----------------------------------------------------------------------------

    def set_limits(
        self,
        session_id: int,
        user: Actor,
        role: Role,
        *,
        channel: int,
        changes: Mapping[str, float],
        confirm: bool = False,
    ) -> LimitsView:
        """New limits of ``channel`` (the fields in ``changes``; the others kept); raising
        any needs ``confirm``."""
        if role is not Role.CLINICIAN:
            raise PermissionDeniedError("only a clinician changes stimulation limits")
        run = self.sessions.run_of(session_id, *OPEN_STATES)
        supervisor = run.runtime.supervisor
        channels = dict(supervisor.guard.channels)
        if channel not in channels:
            raise ParameterError("channel", f"must be one of {sorted(channels)}, got {channel}")
        old = channels[channel]
        channels[channel] = new = replace(old, **changes)
        raised = [name for name, value in changes.items() if value > getattr(old, name)]
        if raised and not confirm:
            raise StateConflictError(
                f'raising {", ".join(raised)} of channel {channel} needs "confirm": true; '
                "nothing was changed"
            )
        with run.acting():
            future = run.runtime.set_limits(channels, user.username, confirm_raise=confirm)
            self.sessions.command(future, refused="limits refused")
        view = LimitsView(session_id, channel, asdict(new), raised)
        self._audit("session.limits", session_id, user, asdict(view))
        return view

    # -- helpers ---------------------------------------------------------------------------

    def _audit(self, action: str, session_id: int, user: Actor, after: dict[str, Any]) -> None:
        self.sessions.audit.submit(
            AuditRecord(
                action=action,
                target=f"session:{session_id}",
                after=json_ready(after),
                actor=user.username,
                station_id=self.sessions.station_id,
            )
        )


def _authorise(run: SessionRun, user: Actor, role: Role, what: str) -> None:
    """A clinician steers any session, a researcher only one they created (403 otherwise)."""
    if role is Role.CLINICIAN:
        return
    if role is Role.RESEARCHER and run.clinician.id == user.id:
        return
    if role is Role.RESEARCHER:
        raise PermissionDeniedError(
            f"a researcher may only {what} a session they created (session {run.session_id} "
            f"was created by {run.clinician.username})"
        )
    raise PermissionDeniedError(f"the {role.value} role may not {what} a session")
