"""Running the guided session's steps as a therapist would: press a button, run the session it
created to its end on the virtual clock, and show the panel the live progress and the end."""

from __future__ import annotations

import numpy as np
import pytest
import viser

from control_core.signals import SAMPLE_PERIOD_S
from server.db import repository
from server.security import Role
from server.services.actor import Actor
from tests.server.station_api import USERS, StationApi
from web.panel_context import LiveFrame
from web.panels.assign import assign
from web.panels.guided_session import GuidedSessionPanel


def run_created_session(api: StationApi, session_id: int, panel: GuidedSessionPanel) -> None:
    """Arm and start ``session_id`` as the session control does, show the running session
    to the panel, run it to its end on the virtual clock and show the end."""
    sessions = api.app.state.sessions
    with api.app.state.session_factory() as db:
        clinician = repository.get_user(db, USERS[Role.CLINICIAN])
    actor = Actor.of(clinician)
    sessions.arm(session_id, actor)
    sessions.start(session_id, actor)
    api.station.run_virtual(max_ticks=10)
    step = next(s for s in panel.steps.values() if s.session_id == session_id)
    latest = api.station.status().latest
    assert latest is not None
    window = {name: np.array([value]) for name, value in latest.items()}
    panel.refresh(LiveFrame(api.station.status(), window))
    assert step.status.content.startswith(f"Session {session_id} running: ")
    assert f"muscle 1: v {latest['v1']:.3f}, {latest['stim_current_mA1']:.3f} mA" in (
        step.status.content
    )
    if step.progress is not None:  # the ticks run of the step's longest time (its 100 %)
        ticks = api.station.status().ticks
        assert ticks > 0
        assert step.progress.visible
        assert step.progress.value == pytest.approx(
            100.0 * ticks * SAMPLE_PERIOD_S / step.planned_s
        )
    api.station.run_virtual()
    api.wait_for_end(session_id)
    panel.refresh(LiveFrame(api.station.status(), {}))


def click(handle: viser.GuiButtonHandle | None) -> None:
    """Press an enabled button."""
    assert handle is not None
    assert not handle.disabled
    assign(handle, True)
