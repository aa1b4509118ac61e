"""A tab of the clinician UI without a browser, and live frames of a simulated session as the
UI's publisher builds them.

:class:`SocketTab` connects to the viser server over a websocket as the browser's page does
(the viser version as subprotocol, then the camera message a page sends first, after which the
server registers the client): the server then holds a real ``ClientHandle`` for it, with the
tab's own GUI, scene and camera. Every message the server sends is decoded from viser's wire
format and kept, so a test reads the notifications the tab really received.
"""

from __future__ import annotations

import threading
import uuid
from typing import Any

import msgspec
import viser
import zstandard
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from server.db import repository
from server.security import Role
from server.services.actor import Actor
from server.station_service import Station
from tests.server.station_api import USERS, StationApi
from tests.waiting import wait_until
from web.panel_context import LiveFrame, PanelContext, UiServices, UiUser

WINDOW_TICKS = 278
"""10 s of ticks at 36 ms: what the publisher hands the panels."""

FIRST_CAMERA = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [3.0, 3.0, 3.0],
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 600,
    "image_width": 800,
    "look_at": [0.0, 0.0, 0.0],
    "up_direction": [0.0, 0.0, 1.0],
}
"""What a page sends first: its camera (the server registers the client on it)."""

_FLUSH = "flush "


def decoded(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one frame: 8 bytes size, 8 bytes compressed size, zstd msgpack (the
    binary buffers after it are not needed here)."""
    size = int.from_bytes(frame[:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    raw = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], size)
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(raw)["messages"]
    return messages


class SocketTab:
    """One browser tab's socket, without the browser (module docstring)."""

    def __init__(self, server: viser.ViserServer) -> None:
        known = set(server.get_clients())
        self._socket = connect(
            f"ws://127.0.0.1:{server.get_port()}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]  # websockets types a subprotocol as a NewType of str
        )
        self._socket.send(msgspec.msgpack.encode(FIRST_CAMERA))
        self._lock = threading.Lock()
        self._messages: list[dict[str, Any]] = []
        self._reader = threading.Thread(target=self._read, name="socket-tab", daemon=True)
        self._reader.start()
        wait_until(lambda: bool(set(server.get_clients()) - known), what="the tab's client")
        [client_id] = set(server.get_clients()) - known
        self.client = server.get_clients()[client_id]

    def _read(self) -> None:
        try:
            for frame in self._socket:
                assert isinstance(frame, bytes)
                with self._lock:
                    self._messages.extend(decoded(frame))
        except ConnectionClosed:
            return

    def notifications(self) -> list[tuple[str, str]]:
        """(title, body) of every notification the tab received so far: the server sends in
        order, so once a marker notification sent now has arrived, all earlier ones have."""
        marker = f"{_FLUSH}{uuid.uuid4().hex}"
        self.client.add_notification(marker, "")
        wait_until(lambda: marker in self._titles(), what="the tab's messages to arrive")
        with self._lock:
            shown = [message["props"] for message in self._messages if _is_notification(message)]
        return [
            (props["title"], props["body"])
            for props in shown
            if not props["title"].startswith(_FLUSH)
        ]

    def _titles(self) -> list[str]:
        with self._lock:
            return [m["props"]["title"] for m in self._messages if _is_notification(m)]

    def close(self) -> None:
        self._socket.close()
        self._reader.join()


def _is_notification(message: dict[str, Any]) -> bool:
    return message["type"] == "NotificationShowMessage"


def context_of(api: StationApi, tab: SocketTab, role: Role) -> PanelContext:
    """``tab`` logged in as ``role``'s user, with the app's services."""
    state = api.app.state
    with state.session_factory() as db:
        actor = Actor.of(repository.get_user(db, USERS[role]))
    services = UiServices(state.settings, state.session_factory, state.sessions, state.station)
    return PanelContext(tab.client, UiUser(actor, role), services)


def frame_of(station: Station) -> LiveFrame:
    """The latest frame as the publisher builds it: the ring's last 10 s (no events: the
    app's own live publisher takes them from the live view)."""
    view = station.view
    assert view is not None
    ring = view.ring
    rows = ring.read(max(ring.written - WINDOW_TICKS, 0)).rows
    window = {name: rows[:, index] for index, name in enumerate(ring.fields)}
    return LiveFrame(station.status(), window)
