"""A browser tab without a browser, for benchmarks: a websocket client of the clinician UI that
speaks viser's protocol (its subprotocol, the camera message a browser sends first, zstd-compressed
msgpack frames), logs in through the login form as a user would, and records when each update of
one labelled number arrives (on this host's monotonic clock) and its value."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from viser._messages import GuiUpdateMessage, Message, ViewerCameraMessage
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Origin, Subprotocol

from web.ui_tab import LOG_IN_LABEL, PASSWORD_LABEL, USERNAME_LABEL

RECV_TIMEOUT_S = 0.2
"""How long the reader waits for a frame before it checks whether it should stop."""

FIRST_CAMERA = ViewerCameraMessage(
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
"""The camera message a page sends first: viser counts the socket as a tab only after it."""


def encoded(message: Message) -> bytes:
    """``message`` in viser's wire format (msgpack), as a page sends it."""
    return msgspec.msgpack.encode(message.as_serializable_dict())


def decoded(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one frame viser sent: a header (sizes), zstd-compressed msgpack, then
    the numpy arrays' raw bytes (each 8-byte aligned), which replace their placeholders."""
    size = int.from_bytes(frame[:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], size)
    payload = msgspec.msgpack.decode(inner)
    arrays, offset = [], 16 + compressed
    for length in payload.get("binaryBufferLengths", ()):
        offset += -offset % 8
        arrays.append(frame[offset : offset + length])
        offset += length
    messages: list[dict[str, Any]] = _with_arrays(payload["messages"], arrays)
    return messages


def _with_arrays(value: Any, arrays: list[bytes]) -> Any:
    """``value`` with every binary placeholder replaced by its numpy array."""
    if isinstance(value, dict):
        if "__binary_index" in value:
            return np.frombuffer(arrays[value["__binary_index"]], dtype=value["dtype"])
        return {key: _with_arrays(item, arrays) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_with_arrays(item, arrays) for item in value]
    return value


@dataclass
class TabClient:
    """One tab on ``url`` logged in as ``username``; ``arrivals`` holds (monotonic s, value) of
    every update of the number labelled ``watched`` once the tab has it."""

    url: str
    origin: str
    username: str
    password: str
    watched: str
    arrivals: list[tuple[float, float]] = field(default_factory=list)
    uuids: dict[str, str] = field(default_factory=dict)
    """Label → uuid of every GUI component the tab was sent."""
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        socket = connect(
            self.url,
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
            origin=Origin(self.origin),
        )
        socket.send(encoded(FIRST_CAMERA))
        self._thread = threading.Thread(target=self._read, args=(socket,), daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def _send(self, socket: ClientConnection, label: str, value: object) -> None:
        socket.send(encoded(GuiUpdateMessage(self.uuids[label], {"value": value})))

    def _read(self, socket: ClientConnection) -> None:
        logged_in = False
        with socket:
            while not self._stop.is_set():
                try:
                    frame = socket.recv(timeout=RECV_TIMEOUT_S)
                except TimeoutError:
                    continue
                except ConnectionClosed:
                    return
                arrived = time.monotonic()
                if not isinstance(frame, bytes):
                    continue
                for message in decoded(frame):
                    self._take(message, arrived)
                if not logged_in and {USERNAME_LABEL, PASSWORD_LABEL, LOG_IN_LABEL} <= set(
                    self.uuids
                ):
                    self._send(socket, USERNAME_LABEL, self.username)
                    self._send(socket, PASSWORD_LABEL, self.password)
                    self._send(socket, LOG_IN_LABEL, True)
                    logged_in = True

    def _take(self, message: dict[str, Any], arrived: float) -> None:
        props = message.get("props")
        if isinstance(props, dict) and isinstance(props.get("label"), str):
            self.uuids[props["label"]] = message["uuid"]
        watched = self.uuids.get(self.watched)
        if (
            message.get("type") == "GuiUpdateMessage"
            and watched is not None
            and message.get("uuid") == watched
            and "value" in message["updates"]
        ):
            self.arrivals.append((arrived, float(message["updates"]["value"])))
