"""The clinician UI: a viser server on its own host and port, one login per browser tab.

viser runs its own websocket server (own port, own asyncio thread) and has no authentication,
so this module adds what the UI needs around it:

- it binds ``ui_host`` (loopback by default), apart from the API's ``host``; the share button
  (a tunnel to share.viser.studio) is off;
- a connection whose ``Origin`` is not one of the UI's own is closed before viser sends it
  anything (:mod:`web.origin`; viser 1.1.1 has no hook for it, so this reads its websocket
  server's table of live connections, a private name of the pinned version);
- nothing is put in the GUI all clients share: every tab builds its own, the login form until
  it logs in (:mod:`web.ui_tab`);
- the live publisher's thread (:class:`server.services.live.LivePublisher`, the one that feeds
  the WebSocket clients) hands it a snapshot at every poll; :meth:`ClinicianUi.publish` builds
  one :class:`~web.panel_context.LiveFrame` of it for every logged-in tab, drops it in each
  tab's mailbox (never blocking); a tab idle for longer than ``ui_idle_logout_s`` logs itself
  out when it takes its next frame.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import viser
from viser import _messages
from viser.infra import WebsockClientConnection

from server.services.live import LivePublisher
from server.services.live_window import LiveSnapshot
from server.services.login_throttle import LoginThrottle
from server.services.user_directory import UserDirectory
from web.origin import allowed_origins, origin_allowed
from web.panel_context import LiveFrame, PanelBuilder, UiServices
from web.panels import PANELS
from web.ui_tab import UiTab

logger = logging.getLogger(__name__)

FOREIGN_ORIGIN_CLOSE_CODE = 1008
"""WebSocket close code "policy violation": sent to a page of another origin."""


class ClinicianUi:
    """The viser server, its tabs and their feed; :meth:`stop` ends them."""

    def __init__(
        self,
        services: UiServices,
        *,
        throttle: LoginThrottle,
        directory: UserDirectory,
        live: LivePublisher | None,
        port: int | None = None,
        panels: Sequence[PanelBuilder] = PANELS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        settings = services.settings
        self.services = services
        self.throttle = throttle
        self.directory = directory
        self.live = live
        self.panels = panels
        self.clock = clock
        self.idle_logout_s = settings.ui_idle_logout_s
        self.tabs: dict[int, UiTab] = {}
        self._addresses: dict[int, str] = {}
        self._lock = threading.Lock()
        self.server = viser.ViserServer(
            host=settings.ui_host,
            port=settings.viser_port if port is None else port,
            label="FES Station",
            verbose=False,
        )
        self.allowed_origins = allowed_origins(
            settings.ui_host, self.port, settings.ui_allowed_origins
        )
        gui = self.server.gui
        gui.configure_theme(show_share_button=False, show_logo=False)
        station = services.station
        gui.set_panel_label(
            f"FES Station {settings.station_id if station is None else station.station_id}"
        )
        websock = self.server._websock_server
        websock.on_client_connect(self._admit)
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._disconnected)
        if live is not None:
            live.listen(self.publish)

    @property
    def port(self) -> int:
        """The port viser bound (it moves on silently when the one asked for is taken)."""
        return self.server.get_port()

    def stop(self) -> None:
        if self.live is not None:
            self.live.unlisten(self.publish)
        with self._lock:
            tabs = list(self.tabs.values())
            self.tabs.clear()
        for tab in tabs:
            tab.close()
        self.server.stop()

    # -- connections -----------------------------------------------------------------------

    async def _admit(self, connection: WebsockClientConnection) -> None:
        """Close a connection from a page of another origin before it receives anything."""
        websock = self.server._websock_server
        socket = websock._live_connections.get(connection.client_id)
        if socket is None:
            return
        origin = socket.request.headers.get("Origin") if socket.request is not None else None
        if not origin_allowed(origin, self.allowed_origins):
            logger.warning("UI connection from origin %r refused", origin)
            await socket.close(FOREIGN_ORIGIN_CLOSE_CODE, "origin not allowed")
            return
        address = socket.remote_address
        self._addresses[connection.client_id] = "unknown" if address is None else str(address[0])

    def _connected(self, client: viser.ClientHandle) -> None:
        tab = UiTab(
            client,
            self.services,
            throttle=self.throttle,
            directory=self.directory,
            address=self._addresses.pop(client.client_id, "unknown"),
            panels=self.panels,
            clock=self.clock,
            idle_logout_s=self.idle_logout_s,
        )

        async def touched(_client_id: int, _message: _messages.GuiUpdateMessage) -> None:
            tab.touch()

        client._websock_connection.register_handler(_messages.GuiUpdateMessage, touched)
        with self._lock:
            self.tabs[client.client_id] = tab

    def _disconnected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            tab = self.tabs.pop(client.client_id, None)
        if tab is not None:
            tab.close()

    # -- the feed --------------------------------------------------------------------------

    def publish(self, snapshot: LiveSnapshot) -> None:
        """One frame for every logged-in tab (on the publisher's thread; never blocks on a
        tab: each takes it on its own thread, and logs itself out there if idle too long)."""
        frame = LiveFrame(snapshot.status, snapshot.window, snapshot.events)
        with self._lock:
            tabs = list(self.tabs.values())
        for tab in tabs:
            if tab.user is not None:
                tab.offer(frame)
