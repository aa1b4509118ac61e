"""A panel's context on the services of a real app, whose notifications the test reads, and
live frames of a simulated session as the UI's publisher builds them."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TypeVar

import viser
from fastapi import FastAPI

from server.db import repository
from server.security import Role
from server.services.actor import Actor
from server.services.live_window import WINDOW_TICKS
from server.station_service import Station
from tests.server.station_api import USERS
from tests.web.socket_tab import SocketTab
from web.panel_context import LiveFrame, PanelContext, UiServices, UiUser


@dataclass
class RecordingContext(PanelContext):
    """A tab's context that also keeps every notification it showed."""

    notifications: list[tuple[str, str, bool]] = field(default_factory=list)

    def notify(self, title: str, body: str, *, error: bool = False) -> None:
        self.notifications.append((title, body, error))
        super().notify(title, body, error=error)

    @property
    def errors(self) -> list[str]:
        return [f"{title}: {body}" for title, body, error in self.notifications if error]


def services_of(app: FastAPI) -> UiServices:
    """The services the REST API of ``app`` uses."""
    state = app.state
    return UiServices(state.settings, state.session_factory, state.sessions, state.station)


def context_for(app: FastAPI, client: viser.ClientHandle, role: Role) -> RecordingContext:
    """The context of ``client`` logged in as the test user of ``role``."""
    with app.state.session_factory() as db:
        actor = Actor.of(repository.get_user(db, USERS[role]))
    return RecordingContext(client, UiUser(actor, role), services_of(app))


PanelT = TypeVar("PanelT")


def panel_in_tab(
    app: FastAPI,
    server: viser.ViserServer,
    role: Role,
    build: Callable[[RecordingContext], PanelT],
) -> Iterator[tuple[PanelT, RecordingContext]]:
    """The panel ``build`` makes in a new socket tab of ``server`` whose user has ``role``,
    with its context; the tab closes when the iteration ends."""
    with SocketTab(server) as tab:
        context = context_for(app, tab.client, role)
        yield build(context), context


def frame_of(station: Station) -> LiveFrame:
    """The latest frame as the publisher builds it: the ring's last window of ticks (no events: the
    app's own live publisher takes them from the live view)."""
    view = station.view
    assert view is not None
    ring = view.ring
    rows = ring.read(max(ring.written - WINDOW_TICKS, 0)).rows
    window = {name: rows[:, index] for index, name in enumerate(ring.fields)}
    return LiveFrame(station.status(), window)
