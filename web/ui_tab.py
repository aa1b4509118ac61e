"""One browser tab of the clinician UI: its login, its panels, its refreshes and its idle time.

Before login the tab's GUI holds the login form only (nothing of a subject, session or the live
state: the UI puts nothing in the GUI every client shares). A login checks the password with the
REST API's service (:func:`server.services.login.log_in`, the same throttle); then the tab's GUI
is rebuilt: the EMERGENCY STOP on top, whoever is logged in and the ``Log out`` button, then every
registered panel. Logging out (or idling past ``ui_idle_logout_s``) clears the tab's GUI and
shows the login form again.

Refreshes run on a thread of the tab's own, fed by a one-frame mailbox: the publisher only
replaces the frame waiting there, so a slow tab skips to the latest frame and never builds a
backlog, nor slows the publisher or the other tabs. A panel whose refresh raises is logged and
named in a notification (once, until it refreshes again), and the others go on.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence

import viser

from server.security import AuthenticationError, Role
from server.services.actor import Actor
from server.services.login import log_in
from server.services.login_throttle import LoginThrottle, LoginThrottledError
from server.services.user_directory import UserDirectory
from web.masked_text import add_masked_text
from web.panel_context import (
    LiveFrame,
    Panel,
    PanelBuilder,
    PanelContext,
    UiServices,
    UiUser,
    notify,
)
from web.panels.assign import assign
from web.panels.emergency_stop import build as build_emergency_stop

logger = logging.getLogger(__name__)

USERNAME_LABEL = "Username"
PASSWORD_LABEL = "Password"
LOG_IN_LABEL = "Log in"
LOG_OUT_LABEL = "Log out"


class UiTab:
    """One connected client (a browser tab) and its login."""

    def __init__(
        self,
        client: viser.ClientHandle,
        services: UiServices,
        *,
        throttle: LoginThrottle,
        directory: UserDirectory,
        address: str,
        panels: Sequence[PanelBuilder],
        clock: Callable[[], float],
        idle_logout_s: float,
    ) -> None:
        self.client = client
        self.services = services
        self.throttle = throttle
        self.directory = directory
        self.address = address
        self.panel_builders = panels
        self.clock = clock
        self.idle_logout_s = idle_logout_s
        self.user: UiUser | None = None
        self.panels: list[Panel] = []
        self.last_interaction = clock()
        self.refreshes = 0
        """Frames this tab's panels were refreshed with so far."""
        self._lock = threading.RLock()  # login state and panels vs. the refresh thread
        self._failing: set[int] = set()  # panels whose last refresh raised
        self._mailbox: LiveFrame | None = None
        self._wake = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(
            target=self._run, name=f"ui-tab-{client.client_id}", daemon=True
        )
        self.show_login()
        self._thread.start()

    # -- login -----------------------------------------------------------------------------

    def show_login(self) -> None:
        """Clear the tab's GUI and show the login form only."""
        with self._lock:
            self.user, self.panels = None, []
            self._failing.clear()
            self.client.gui.reset()
            self.client.scene.reset()
            gui = self.client.gui
            gui.add_markdown("**FES Station**: log in to continue.")
            username = gui.add_text(USERNAME_LABEL, "")
            password = add_masked_text(gui, PASSWORD_LABEL)
            button = gui.add_button(LOG_IN_LABEL)
            button.on_click(lambda _: self._log_in_from(username, password))

    def _log_in_from(self, username: viser.GuiTextHandle, password: viser.GuiTextHandle) -> None:
        if not self.log_in(username.value, password.value):
            assign(password, "")

    def log_in(self, username: str, password: str) -> bool:
        """Check the password as the REST login does; on success build the panels."""
        self.touch()
        try:
            user = log_in(
                self.services.session_factory,
                self.throttle,
                self.directory,
                username=username,
                password=password,
                address=self.address,
            )
        except (LoginThrottledError, AuthenticationError) as refused:  # the text names any wait
            self.notify("Log in refused", str(refused), error=True)
            return False
        self._build(UiUser(Actor(user.id, user.username), Role.parse(user.role)))
        return True

    def _build(self, user: UiUser) -> None:
        with self._lock:
            self.client.gui.reset()
            self.user = user
            context = PanelContext(self.client, user, self.services)
            panels: list[Panel] = [build_emergency_stop(context)]
            gui = self.client.gui
            gui.add_markdown(f"Logged in as **{user.username}** ({user.role.value})")
            gui.add_button(LOG_OUT_LABEL).on_click(lambda _: self.log_out())
            for builder in self.panel_builders:
                try:
                    panels.append(builder(context))
                except Exception:
                    logger.exception("building panel %r failed", builder)
                    self.notify(
                        "A panel failed", f"{_name(builder)} could not be built", error=True
                    )
            self.panels = panels
            self.last_interaction = self.clock()

    def log_out(self, why: str | None = None) -> None:
        """Back to the login form (``why``: shown to the tab, e.g. the idle logout)."""
        self.show_login()
        if why is not None:
            self.notify("Logged out", why)

    # -- idle ------------------------------------------------------------------------------

    def touch(self) -> None:
        """The tab was used (any GUI interaction): its idle time starts again."""
        self.last_interaction = self.clock()

    def idle_for(self) -> float:
        return self.clock() - self.last_interaction

    # -- refreshes -------------------------------------------------------------------------

    def offer(self, frame: LiveFrame) -> None:
        """The latest frame for this tab (replacing one it has not taken yet); never blocks."""
        with self._wake:
            self._mailbox = frame
            self._wake.notify()

    def close(self) -> None:
        """The tab disconnected: its refresh thread ends."""
        with self._wake:
            self._closed = True
            self._wake.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join()

    def _run(self) -> None:
        while True:
            with self._wake:
                while self._mailbox is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                frame, self._mailbox = self._mailbox, None
            if frame is not None:
                self.refresh(frame)

    def refresh(self, frame: LiveFrame) -> None:
        """Refresh every panel of the tab with ``frame`` (nothing before login); a tab idle for
        longer than ``idle_logout_s`` is logged out instead."""
        with self._lock:
            if self.user is None:
                return
            if self.idle_for() > self.idle_logout_s:
                self.log_out(f"no activity for {self.idle_logout_s:.0f} s")
                return
            for panel in self.panels:
                key = id(panel)
                try:
                    panel.refresh(frame)
                except Exception:
                    if key not in self._failing:
                        self._failing.add(key)
                        logger.exception("refreshing panel %r failed", panel)
                        self.notify(
                            "A panel failed", f"{_name(panel)} stopped updating", error=True
                        )
                else:
                    self._failing.discard(key)
            self.refreshes += 1

    def notify(self, title: str, body: str, *, error: bool = False) -> None:
        notify(self.client, title, body, error=error)


def _name(thing: object) -> str:
    """The panel module a builder or a panel comes from (``session_control``), for messages."""
    module = getattr(thing, "__module__", None) or type(thing).__module__
    return module.rsplit(".", 1)[-1]
