"""What a panel needs to know about the session a live frame belongs to, read once per session.

The live frame carries the station's status (session id, phase, supervisor) but not who created
the session or its safe angle range; both are in the session's row, which a panel must not read
at every refresh (the publisher calls it at >= 10 Hz). :class:`SessionFacts` reads the row when
the frame's session changes and keeps the answer.
"""

from __future__ import annotations

from dataclasses import dataclass

from server.db.errors import NotFoundError
from server.security import Role
from web.panel_context import LiveFrame, UiServices, UiUser


@dataclass(frozen=True, slots=True)
class SessionFact:
    """The session's creator and its safe angle range (the supervisor's, from its snapshot)."""

    session_id: int
    clinician: str
    angle_range_rad: tuple[float, float]

    def may_steer(self, user: UiUser) -> bool:
        """Whether ``user`` may steer it live: a clinician any session, a researcher their own
        (the live-control service's rule; the panel only greys out what it would refuse)."""
        if user.role is Role.CLINICIAN:
            return True
        return user.role is Role.RESEARCHER and user.username == self.clinician


class SessionFacts:
    """The :class:`SessionFact` of the latest frame's session (None: no session, or unknown)."""

    def __init__(self, services: UiServices) -> None:
        self._services = services
        self._fact: SessionFact | None = None

    def of(self, frame: LiveFrame) -> SessionFact | None:
        session_id = frame.status.session_id
        if session_id is None:
            return None
        if self._fact is None or self._fact.session_id != session_id:
            try:
                view = self._services.sessions.view(session_id)
            except NotFoundError:
                return None
            low, high = view.parameter_snapshot["angle_range_rad"]
            self._fact = SessionFact(session_id, view.clinician, (float(low), float(high)))
        return self._fact
