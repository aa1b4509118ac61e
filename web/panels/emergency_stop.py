"""The EMERGENCY STOP: a large red button at the top of every logged-in tab.

Any logged-in user may press it (a viewer too, like the REST route): it calls the session
service's priority stop, which reaches the runtime before any database work, and confirms at
once in the tab (a notification and the status line below the button) with the supervisor's
state read after the stop. The status line then follows the live state.
"""

from __future__ import annotations

from dataclasses import dataclass

import viser

from server.services.sessions import EmergencyStopView
from server.station_service import StationStatus
from web.panel_context import LiveFrame, PanelContext
from web.panels.supervisor_words import SUPERVISOR_MEANINGS, faults_words, supervisor_words

LABEL = "EMERGENCY STOP"
SOURCE = "clinician UI"


@dataclass
class EmergencyStopPanel:
    context: PanelContext
    button: viser.GuiButtonHandle
    state: viser.GuiMarkdownHandle
    last: EmergencyStopView | None = None

    def press(self) -> EmergencyStopView:
        """Stimulation off at once; the tab is told the supervisor's state after it."""
        view = self.context.services.sessions.emergency_stop(self.context.user.actor, source=SOURCE)
        self.last = view
        meaning = SUPERVISOR_MEANINGS.get(view.state, "")
        self.state.content = f"**Stimulation off** (emergency stop): {view.state}, {meaning}"
        self.context.notify(
            "EMERGENCY STOP: stimulation off", f"Supervisor {view.state}: {meaning}. {view.detail}"
        )
        return view

    def refresh(self, frame: LiveFrame) -> None:
        self.state.content = _status_line(frame.status)


def _status_line(status: StationStatus) -> str:
    return f"Stimulation: **{supervisor_words(status)}** ({faults_words(status)})"


def build(context: PanelContext) -> EmergencyStopPanel:
    gui = context.gui
    button = gui.add_button(LABEL, color="red", icon=viser.Icon.ALERT_OCTAGON, order=-1000.0)
    state = gui.add_markdown("Stimulation: (waiting for the station)", order=-999.0)
    panel = EmergencyStopPanel(context, button, state)

    @button.on_click
    def _(_: object) -> None:
        panel.press()

    return panel
