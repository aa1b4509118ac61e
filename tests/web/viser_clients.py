"""Browser tabs without a browser: a websocket that speaks viser's handshake, and the GUI
handles of the tab it becomes, found by label."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import msgspec
import viser
import zstandard
from viser._messages import GuiUpdateMessage, Message, ViewerCameraMessage
from websockets.sync.client import ClientConnection, connect

from tests.waiting import wait_until
from web.clinician_ui import ClinicianUi
from web.ui_tab import UiTab

SUBPROTOCOL = f"viser-v{viser.__version__}"


def _encoded(message: Message) -> bytes:
    return msgspec.msgpack.encode(message.as_serializable_dict())


def send_edit(socket: ClientConnection, edited: Any, value: object) -> None:
    """What a browser sends when its user edits the input ``edited``."""
    socket.send(_encoded(GuiUpdateMessage(edited._impl.uuid, {"value": value})))


def _camera() -> bytes:
    """The first message a viser client sends: the server registers the tab on it."""
    message = ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.0, 0.0, 1.0),
        fov=1.0,
        near=0.01,
        far=100.0,
        image_height=480,
        image_width=640,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
    )
    return _encoded(message)


def own_origin(ui: ClinicianUi) -> str:
    return f"http://127.0.0.1:{ui.port}"


def open_socket(ui: ClinicianUi, origin: str | None) -> ClientConnection:
    return connect(
        f"ws://127.0.0.1:{ui.port}",
        subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
        origin=origin,  # type: ignore[arg-type]
    )


def open_tab(ui: ClinicianUi, socket_list: list[ClientConnection]) -> UiTab:
    """A new tab of ``ui`` (its socket kept in ``socket_list``, to close)."""
    before = set(ui.tabs)
    socket = open_socket(ui, own_origin(ui))
    socket_list.append(socket)
    socket.send(_camera())
    wait_until(lambda: bool(set(ui.tabs) - before), what="the tab to connect")
    [client_id] = set(ui.tabs) - before
    return ui.tabs[client_id]


def _walk(container: Any) -> Iterator[Any]:
    for child in list(container._children.values()):
        yield child
        if hasattr(child, "_children"):
            yield from _walk(child)


def handles(tab: UiTab) -> list[Any]:
    """Every GUI handle of the tab, in folders too, and in open modals."""
    gui = tab.client.gui
    found = list(_walk(gui._container_handle_from_uuid["root"]))
    for modal in list(gui._modal_handle_from_uuid.values()):
        found.extend(_walk(modal))
    return found


def labels(tab: UiTab) -> list[str]:
    return [label for handle in handles(tab) if (label := getattr(handle, "label", None))]


def handle(tab: UiTab, label: str) -> Any:
    """The tab's one handle labelled ``label``."""
    [found] = [h for h in handles(tab) if getattr(h, "label", None) == label]
    return found


def click(tab: UiTab, label: str) -> None:
    """Press the button labelled ``label`` (its callbacks run before this returns)."""
    handle(tab, label).value = True


def log_in(tab: UiTab, username: str, password: str) -> None:
    handle(tab, "Username").value = username
    handle(tab, "Password").value = password
    click(tab, "Log in")


def _decoded(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one frame viser sent (its header, then zstd-compressed msgpack)."""
    size = int.from_bytes(frame[:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], size)
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(inner)["messages"]
    return messages


def received_until(socket: ClientConnection, marker: str) -> list[dict[str, Any]]:
    """Every message the socket received up to the first one whose text holds ``marker``."""
    received: list[dict[str, Any]] = []
    while True:
        frame = socket.recv(timeout=10.0)
        assert isinstance(frame, bytes)
        for message in _decoded(frame):
            received.append(message)
            if marker in repr(message):
                return received
