"""Session control: Arm (confirmed in a modal naming the subject and its channel limits), Start,
Pause, Resume, Stop, and the supervisor's state and faults in words, with θ.

The panel drives the station's session: the newest open one on this station (created, armed,
running or paused), looked up when the live status changes and when a button is pressed. Every
button goes through the session service as the REST routes do, with the same permissions
(:mod:`server.security`): a role that may not act sees the buttons disabled, and the service
refuses it anyway (the check runs in :meth:`PanelContext.act`, so a refusal is a notification).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import viser
from sqlalchemy import select
from sqlalchemy.orm import Session
from viser._gui_handles import GuiModalHandle

from server.db.models import SessionState, StimulationSession
from server.security import Permission, has_permission, require_permission
from server.services.session_queries import SessionView, session_view
from server.services.sessions import OPEN_STATES
from server.station_service import StationStatus
from web.panel_context import LiveFrame, PanelContext
from web.panels.assign import assign
from web.panels.supervisor_words import faults_words, supervisor_words

THETA_LABEL = "θ (rad)"
CONTROLLED_STATES = (SessionState.CREATED, *OPEN_STATES)

ACTIONS: dict[str, Permission] = {
    "Arm": Permission.ARM_STIMULATION,
    "Start": Permission.RUN_PROTOCOL,
    "Pause": Permission.RUN_PROTOCOL,
    "Resume": Permission.ARM_STIMULATION,
    "Stop": Permission.RUN_PROTOCOL,
}
"""Each button and the permission its REST route requires."""


def station_session(db: Session, station_id: str) -> SessionView | None:
    """The newest session of this station that is not over, if any."""
    row = db.scalars(
        select(StimulationSession)
        .where(StimulationSession.station_id == station_id)
        .where(StimulationSession.state.in_(CONTROLLED_STATES))
        .order_by(StimulationSession.id.desc())
        .limit(1)
    ).first()
    return None if row is None else session_view(db, row)


def limits_text(view: SessionView) -> str:
    """The channel limits of ``view``'s snapshot, one line per channel."""
    limits: dict[str, dict[str, Any]] = view.parameter_snapshot.get("limits", {})
    lines = [
        f"- channel {channel} ({row.get('muscle', '?')}): ≤ {row['max_current_mA']} mA, "
        f"≤ {row['max_pulse_width_us']} µs, ≤ {row['max_charge_nC']} nC"
        for channel, row in sorted(limits.items())
    ]
    return "\n".join(lines) or "- (no channel limits in the session's snapshot)"


@dataclass
class SessionControlPanel:
    context: PanelContext
    summary: viser.GuiMarkdownHandle
    supervisor: viser.GuiMarkdownHandle
    theta: viser.GuiNumberHandle
    buttons: dict[str, viser.GuiButtonHandle]
    session: SessionView | None = None
    _status: StationStatus | None = field(default=None, repr=False)
    _created: int = field(default=-1, repr=False)  # the service's count at the last look-up

    def look_up(self) -> SessionView | None:
        """The station's session now (from the database), shown in the summary."""
        services = self.context.services
        with services.session_factory() as db:
            self.session = station_session(db, services.settings.station_id)
        if self.session is None:
            self.summary.content = "**Session:** none open on this station"
        else:
            self.summary.content = (
                f"**Session {self.session.id}** of subject **{self.session.subject_code}**: "
                f"{self.session.state.value}"
            )
        return self.session

    def act(self, action: str) -> SessionView | None:
        """Press ``action`` (one of :data:`ACTIONS`) on the station's session, as this user."""
        session = self.look_up()
        if session is None:
            self.context.notify(f"{action}: refused", "no open session on this station", error=True)
            return None
        user = self.context.user
        service = self.context.services.sessions
        calls: dict[str, Callable[[int, Any], SessionView]] = {
            "Arm": service.arm,
            "Start": service.start,
            "Pause": service.pause,
            "Resume": service.resume,
            "Stop": service.stop,
        }

        def run(_db: Session) -> SessionView:
            require_permission(user.role, ACTIONS[action])
            return calls[action](session.id, user.actor)

        done = self.context.act(action, run)
        self.look_up()
        return done

    def confirm_arm(self) -> GuiModalHandle | None:
        """The modal that arms once confirmed: it names the subject and its channel limits."""
        session = self.look_up()
        if session is None:
            self.context.notify("Arm: refused", "no open session on this station", error=True)
            return None
        gui = self.context.gui
        with gui.add_modal(f"Arm stimulation of {session.subject_code}?") as modal:
            gui.add_markdown(
                f"Session {session.id}, subject **{session.subject_code}**, within these "
                f"channel limits:\n\n{limits_text(session)}"
            )
            confirm = gui.add_button("Arm now", color="red")
            cancel = gui.add_button("Cancel")

        def arm(_: object) -> None:
            modal.close()
            self.act("Arm")

        confirm.on_click(arm)
        cancel.on_click(lambda _: modal.close())
        return modal

    def refresh(self, frame: LiveFrame) -> None:
        """The supervisor and θ of the frame; the session looked up again when the station's
        state changed or a session was created (here, in another tab or over REST)."""
        status = frame.status
        created = self.context.services.sessions.created
        if (
            self._status is None
            or created != self._created
            or (status.session_id, status.supervisor, status.running)
            != (self._status.session_id, self._status.supervisor, self._status.running)
        ):
            self._created = created
            self.look_up()
        self._status = status
        self.supervisor.content = (
            f"**Supervisor:** {supervisor_words(status)}  \n**Faults:** {faults_words(status)}"
        )
        if status.latest is not None:
            assign(self.theta, round(float(status.latest["theta"]), 3))


def build(context: PanelContext) -> SessionControlPanel:
    gui = context.gui
    with gui.add_folder("Session control"):
        summary = gui.add_markdown("**Session:** looking up")
        supervisor = gui.add_markdown("**Supervisor:** (waiting for the station)")
        theta = gui.add_number(THETA_LABEL, initial_value=0.0, step=0.001, disabled=True)
        buttons = {
            action: gui.add_button(
                action, disabled=not has_permission(context.user.role, permission)
            )
            for action, permission in ACTIONS.items()
        }
    panel = SessionControlPanel(context, summary, supervisor, theta, buttons)

    @buttons["Arm"].on_click
    def _(_: object) -> None:
        panel.confirm_arm()

    for action in ("Start", "Pause", "Resume", "Stop"):
        buttons[action].on_click(_pressing(panel, action))
    panel.look_up()
    return panel


def _pressing(panel: SessionControlPanel, action: str) -> Callable[[object], None]:
    def press(_: object) -> None:
        panel.act(action)

    return press
