"""``/sessions/{id}/setpoints``, ``/tuning``, ``/limits``: live control of the running session
(``server.services.live_control``).

Roles: setpoints and tuning need ``run_protocol`` and, for a researcher, a session they created;
limits need ``edit_limits`` (clinicians). Each change applies at the next tick boundary and is
audited; a refused one changes nothing (409 naming the state, 422 naming the field).
"""

from __future__ import annotations

from fastapi import APIRouter, Request

from server.api.deps import LimitsEditor, ProtocolRunner
from server.api.live_control_schemas import (
    LimitsRead,
    LimitsUpdate,
    ManualSetpoints,
    SetpointsRead,
    SetpointsUpdate,
    TuningRead,
    TuningUpdate,
)
from server.api.routes.sessions import SessionId
from server.security import Role
from server.services.actor import Actor
from server.services.live_control import (
    LimitsView,
    LiveControlService,
    SetpointsView,
    TuningView,
)

router = APIRouter(prefix="/sessions", tags=["sessions"])


def _service(request: Request) -> LiveControlService:
    return LiveControlService(request.app.state.sessions)


@router.put("/{session_id}/setpoints", response_model=SetpointsRead)
def put_setpoints(
    session_id: SessionId, body: SetpointsUpdate, user: ProtocolRunner, request: Request
) -> SetpointsView:
    """Hold a manual target angle and co-contraction (``"mode": "manual"``; 409 unless the
    session runs angle control) or return to the protocol (``"mode": "protocol"``)."""
    service, actor = _service(request), Actor.of(user)
    if isinstance(body, ManualSetpoints):
        return service.set_setpoints(
            session_id,
            actor,
            Role(user.role),
            manual=True,
            theta_ref_rad=body.theta_ref_rad,
            Tcc_d=body.Tcc_d,
        )
    return service.set_setpoints(session_id, actor, Role(user.role), manual=False)


@router.put("/{session_id}/tuning", response_model=TuningRead)
def put_tuning(
    session_id: SessionId, body: TuningUpdate, user: ProtocolRunner, request: Request
) -> TuningView:
    """Re-design a λ-controller's gain from its calibrated recruitment slope, applied
    bumplessly; ``save`` stores it as a new calibration version of the subject."""
    return _service(request).tune(
        session_id,
        Actor.of(user),
        Role(user.role),
        muscle=body.muscle,
        pole=body.pole,
        time_constant_s=body.time_constant_s,
        save=body.save,
    )


@router.put("/{session_id}/limits", response_model=LimitsRead)
def put_limits(
    session_id: SessionId, body: LimitsUpdate, user: LimitsEditor, request: Request
) -> LimitsView:
    """New limits of one channel: lowered at once, raised only with ``"confirm": true``."""
    return _service(request).set_limits(
        session_id,
        Actor.of(user),
        Role(user.role),
        channel=body.channel,
        changes=body.changes(),
        confirm=body.confirm,
    )
