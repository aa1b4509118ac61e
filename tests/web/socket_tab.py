"""A browser tab without a browser: a websocket client of a live viser server that viser counts
as a connected tab.

:class:`SocketTab` connects as the browser's page does (viser's version as subprotocol, the
page's own origin, then the camera message a page sends first, on which the server registers
the client), so the server holds a real ``viser.ClientHandle`` with the tab's own GUI, scene and
camera. Every message the server sends is decoded from viser's wire format and kept, so a test
reads what the tab really received.
"""

from __future__ import annotations

import threading
import uuid
from types import TracebackType
from typing import Any

import viser
from viser._messages import GuiUpdateMessage
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from bench.viser_tab_client import FIRST_CAMERA, decoded, encoded
from tests.waiting import wait_until

_FLUSH = "flush "


def own_origin(server: viser.ViserServer) -> str:
    """The origin of the page ``server`` serves."""
    return f"http://127.0.0.1:{server.get_port()}"


def open_socket(server: viser.ViserServer, origin: str | None) -> ClientConnection:
    """A websocket to ``server`` as a page of ``origin`` opens it (nothing sent yet)."""
    return connect(
        f"ws://127.0.0.1:{server.get_port()}",
        subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
        origin=origin,  # type: ignore[arg-type]  # websockets types an origin as a NewType of str
    )


class SocketTab:
    """One browser tab's socket, without the browser (module docstring); close it after use."""

    def __init__(self, server: viser.ViserServer) -> None:
        known = set(server.get_clients())
        self._socket = open_socket(server, own_origin(server))
        self._socket.send(encoded(FIRST_CAMERA))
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

    def received(self) -> list[dict[str, Any]]:
        """Every message the tab received so far."""
        with self._lock:
            return list(self._messages)

    def received_until(self, marker: str) -> list[dict[str, Any]]:
        """Every message the tab received up to the first one whose text holds ``marker``."""

        def marked() -> int | None:
            for index, message in enumerate(self.received()):
                if marker in repr(message):
                    return index
            return None

        wait_until(lambda: marked() is not None, what=f"a message holding {marker!r}")
        index = marked()
        assert index is not None
        return self.received()[: index + 1]

    def notifications(self) -> list[tuple[str, str]]:
        """(title, body) of every notification the tab received so far: the server sends in
        order, so once a marker notification sent now has arrived, all earlier ones have."""
        marker = f"{_FLUSH}{uuid.uuid4().hex}"
        self.client.add_notification(marker, "")
        shown = [m["props"] for m in self.received_until(marker) if _is_notification(m)]
        return [
            (props["title"], props["body"])
            for props in shown
            if not props["title"].startswith(_FLUSH)
        ]

    def send_edit(self, edited: Any, value: object) -> None:
        """What a browser sends when its user edits the input ``edited``."""
        self._socket.send(encoded(GuiUpdateMessage(edited._impl.uuid, {"value": value})))

    def close(self) -> None:
        self._socket.close()
        self._reader.join()

    def __enter__(self) -> SocketTab:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def _is_notification(message: dict[str, Any]) -> bool:
    return message["type"] == "NotificationShowMessage"
