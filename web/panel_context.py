"""What every panel of the clinician UI is given, and what it gives back.

The UI is one viser server; each browser tab is a viser client with its own login. Once a tab
has logged in, the UI builds every panel for that tab with a :class:`PanelContext`: the tab's
client (its own GUI handles), the user and role it logged in as, and the station's services,
the same ones the REST API calls (a panel never reaches past them: no repository writes of its
own, no runtime commands). A panel returns an object with ``refresh``, which the UI's publisher
thread calls with the latest :class:`LiveFrame` at a bounded rate (never the control thread).

Callbacks of viser handles run on viser's worker threads; :meth:`PanelContext.act` runs a
service call in its own database session there and turns a refusal into a notification in the
tab that acted, so a panel's callback is one line and never raises into viser.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np
import viser
from sqlalchemy.orm import Session, sessionmaker

from control_core.errors import ParameterError
from server.db.errors import (
    AlreadyExistsError,
    ImmutableRecordError,
    InvalidSessionTransitionError,
    NotFoundError,
    VersionConflictError,
)
from server.security import PermissionDeniedError, Role
from server.services.actor import Actor
from server.services.errors import StateConflictError
from server.services.live_control import LiveControlService
from server.services.sessions import SessionService
from server.settings import Settings
from server.station_service import Station, StationStatus

Result = TypeVar("Result")

REFUSALS: tuple[type[Exception], ...] = (
    ParameterError,
    NotFoundError,
    AlreadyExistsError,
    VersionConflictError,
    ImmutableRecordError,
    InvalidSessionTransitionError,
    StateConflictError,
    PermissionDeniedError,
)
"""What a service raises to refuse an action (the REST API's 4xx): shown, never raised."""


@dataclass(frozen=True, slots=True)
class UiUser:
    """Who a tab logged in as."""

    actor: Actor
    role: Role

    @property
    def username(self) -> str:
        return self.actor.username


@dataclass(frozen=True, slots=True)
class UiServices:
    """The station's services, shared with the REST API (``app.state``)."""

    settings: Settings
    session_factory: sessionmaker[Session]
    sessions: SessionService
    station: Station | None

    @property
    def live_control(self) -> LiveControlService:
        return LiveControlService(self.sessions)


@dataclass(frozen=True, slots=True)
class LiveFrame:
    """What the publisher hands every panel at each refresh."""

    status: StationStatus
    window: Mapping[str, np.ndarray]
    """The last ticks (about 10 s) of the running or last session, one array per recorded
    field (``t``, ``theta``, ``theta_ref``, ...), oldest first; empty before any session."""
    events: list[dict[str, Any]] = field(default_factory=list)
    """The session's events so far, newest first (as the live stream sends them)."""


class Panel(Protocol):
    """A panel of one tab: built once after login, refreshed by the publisher thread."""

    def refresh(self, frame: LiveFrame) -> None: ...


@dataclass
class PanelContext:
    """One logged-in tab, as a panel sees it."""

    client: viser.ClientHandle
    user: UiUser
    services: UiServices

    @property
    def gui(self) -> viser.GuiApi:
        return self.client.gui

    def notify(self, title: str, body: str, *, error: bool = False) -> None:
        """A notification in this tab only."""
        notify(self.client, title, body, error=error)

    def act(self, what: str, action: Callable[[Session], Result]) -> Result | None:
        """Run ``action`` in a database session of its own and commit; a refusal (the REST
        API's 4xx) becomes an error notification naming ``what``, and None is returned."""
        with self.services.session_factory() as db:
            try:
                result = action(db)
                db.commit()
            except REFUSALS as refusal:
                db.rollback()
                self.notify(f"{what}: refused", str(refusal), error=True)
                return None
        return result


def notify(client: viser.ClientHandle, title: str, body: str, *, error: bool = False) -> None:
    """A notification in ``client``'s tab only: an error stays until closed."""
    client.add_notification(
        title, body, color="red" if error else None, auto_close_seconds=None if error else 5.0
    )


PanelBuilder = Callable[[PanelContext], Panel]
"""A panel module's ``build``: the panel's handles are created in ``context.gui``."""
