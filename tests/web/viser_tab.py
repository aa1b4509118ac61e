"""A browser tab without a browser: a websocket client of a live viser server that viser counts
as a connected tab (it sends the camera message a browser sends first), so panels are built on a
real :class:`viser.ClientHandle`; and a panel context on the services of a real app whose
notifications the test can read."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import msgspec
import viser
from fastapi import FastAPI
from viser._messages import ViewerCameraMessage
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.typing import Subprotocol

from server.db import repository
from server.security import Role
from server.services.actor import Actor
from tests.server.station_api import USERS
from tests.waiting import wait_until
from web.panel_context import PanelContext, UiServices, UiUser

_FIRST_CAMERA = ViewerCameraMessage(
    wxyz=(1.0, 0.0, 0.0, 0.0),
    position=(0.0, 0.0, 1.0),
    fov=1.0,
    near=0.01,
    far=100.0,
    image_height=720,
    image_width=1280,
    look_at=(0.0, 0.0, 0.0),
    up_direction=(0.0, 0.0, 1.0),
)


@contextmanager
def connected_tab(server: viser.ViserServer) -> Iterator[viser.ClientHandle]:
    """A tab connected to ``server`` (its messages read and dropped) as viser's client handle."""
    before = set(server.get_clients())
    with connect(
        f"ws://127.0.0.1:{server.get_port()}",
        subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
    ) as socket:
        socket.send(msgspec.msgpack.encode(_FIRST_CAMERA.as_serializable_dict()))
        closed = threading.Event()

        def drain() -> None:
            while not closed.is_set():
                try:
                    socket.recv(timeout=0.1)
                except TimeoutError:
                    continue
                except ConnectionClosed:
                    return

        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
        wait_until(lambda: bool(set(server.get_clients()) - before), what="the tab to connect")
        (client_id,) = set(server.get_clients()) - before
        try:
            yield server.get_clients()[client_id]
        finally:
            closed.set()
            reader.join()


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
        user = repository.get_user(db, USERS[role])
        actor = Actor.of(user)
    return RecordingContext(client, UiUser(actor, role), services_of(app))
