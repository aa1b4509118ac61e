"""The clinician UI's panels, one module each, and the registry the UI builds them from.

:data:`PANELS` lists each panel module's ``build`` (a :class:`~web.panel_context.PanelBuilder`)
in the order they appear in a logged-in tab, below the EMERGENCY STOP (which the UI builds
first in every tab, whatever this list holds: :mod:`web.panels.emergency_stop`).
"""

from __future__ import annotations

from web.panel_context import PanelBuilder
from web.panels import (
    arm_view,
    events,
    guided_session,
    live_control,
    live_plots,
    session_control,
    subject,
)

PANELS: list[PanelBuilder] = [
    session_control.build,
    subject.build,
    guided_session.build,
    live_control.build,
    live_plots.build,
    arm_view.build,
    events.build,
]
"""Every panel of a logged-in tab, top to bottom (add a module's ``build`` here)."""
