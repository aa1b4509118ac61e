"""A tab of the clinician UI as a panel sees it, without a browser, and live frames of a
simulated session as the UI's publisher builds them.

A viser ``ClientHandle`` exists only for a connected browser, so a tab here is :class:`Tab`:
the server's own GUI, scene and atomic block, a camera of its own (the server has one only per
client) and a list of the notifications the tab got: the part of a client a panel uses.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, cast

import viser

from server.db import repository
from server.security import Role
from server.services.actor import Actor
from server.station_service import Station
from tests.server.station_api import USERS, StationApi
from web.panel_context import LiveFrame, PanelContext, UiServices, UiUser

WINDOW_TICKS = 278
"""10 s of ticks at 36 ms: what the publisher hands the panels."""


@dataclass
class Camera:
    position: tuple[float, float, float] = (3.0, 3.0, 3.0)
    look_at: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Tab:
    """The part of a viser client a panel uses: GUI, scene, camera, atomic, notifications."""

    server: viser.ViserServer
    camera: Camera = field(default_factory=Camera)
    notifications: list[tuple[str, str]] = field(default_factory=list)

    @property
    def gui(self) -> viser.GuiApi:
        return self.server.gui

    @property
    def scene(self) -> viser.SceneApi:
        return self.server.scene

    def atomic(self) -> AbstractContextManager[None]:
        return self.server.atomic()

    def add_notification(self, title: str, body: str, **_style: Any) -> None:
        self.notifications.append((title, body))


def tab(api: StationApi, server: viser.ViserServer, role: Role) -> tuple[PanelContext, Tab]:
    state = api.app.state
    with state.session_factory() as db:
        actor = Actor.of(repository.get_user(db, USERS[role]))
    services = UiServices(state.settings, state.session_factory, state.sessions, state.station)
    client = Tab(server)
    context = PanelContext(cast(viser.ClientHandle, client), UiUser(actor, role), services)
    return context, client


def frame_of(station: Station) -> LiveFrame:
    """The latest frame as the publisher builds it: the ring's last 10 s (no events: the
    app's own live publisher takes them from the live view)."""
    view = station.view
    assert view is not None
    ring = view.ring
    rows = ring.read(max(ring.written - WINDOW_TICKS, 0)).rows
    window = {name: rows[:, index] for index, name in enumerate(ring.fields)}
    return LiveFrame(station.status(), window)
