"""The users the station knows, in memory: who may use a token while the database is away.

An emergency stop, a heartbeat and the live view authenticate from the token alone (its
signature and expiry) plus this directory's role and active flag of its user, so that a
database that is down, locked or slow cannot block them. The directory follows the database
whenever it can be read:

* :meth:`UserDirectory.reload` reads every user; the app does it when it opens the database and
  then every :data:`RELOAD_INTERVAL_S` on its own thread (a failed read keeps what was known);
* every request authenticated against the database (:meth:`remember` in ``get_current_user``),
  every login, deactivation, reactivation and password change update the user concerned at
  once.

So a user deactivated (or whose role or password changed) while the database is reachable loses that
access within one reload interval at the latest, at once when done through the API; while the
database is unreachable, the last state it reported holds.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from server.db.models import User
from server.security import Role

logger = logging.getLogger(__name__)

RELOAD_INTERVAL_S = 5.0
"""How often the directory re-reads every user from the database."""


@dataclass(frozen=True, slots=True)
class KnownUser:
    """A user as the database last reported them."""

    id: int
    username: str
    role: Role
    is_active: bool
    token_generation: int

    @classmethod
    def of(cls, user: User) -> KnownUser:
        return cls(
            user.id, user.username, Role.parse(user.role), user.is_active, user.token_generation
        )


class UserDirectory:
    """Username → :class:`KnownUser`, refreshed from the database (module docstring)."""

    def __init__(
        self, session_factory: sessionmaker[Session], reload_interval_s: float = RELOAD_INTERVAL_S
    ) -> None:
        self.session_factory = session_factory
        self.reload_interval_s = reload_interval_s
        self._users: dict[str, KnownUser] = {}  # replaced whole or per key: atomic under the GIL
        self._stopping = threading.Event()
        self._thread = threading.Thread(
            target=self._reload_periodically, name="user-directory", daemon=True
        )

    def get(self, username: str) -> KnownUser | None:
        """What the database last said of ``username`` (None: no such user)."""
        return self._users.get(username)

    def is_last_active_admin(self, username: str) -> bool:
        """Whether ``username`` is the one active administrator the station has (the login
        throttle never keeps that account out for long)."""
        admins = [
            known.username
            for known in list(self._users.values())
            if known.is_active and known.role is Role.ADMIN
        ]
        return admins == [username]

    def remember(self, user: User) -> None:
        """``user`` as just read from the database."""
        self._users[user.username] = KnownUser.of(user)

    def forget(self, username: str) -> None:
        """The database no longer has ``username``."""
        self._users.pop(username, None)

    def reload(self) -> None:
        """Read every user from the database (raises what the database raises)."""
        with self.session_factory() as db:
            users = {user.username: KnownUser.of(user) for user in db.scalars(select(User))}
        self._users = users

    def start(self) -> UserDirectory:
        """Reload every :attr:`reload_interval_s` on a thread of its own."""
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join(self.reload_interval_s)

    def _reload_periodically(self) -> None:
        failing = False
        while not self._stopping.wait(self.reload_interval_s):
            try:
                self.reload()
            except Exception as error:  # the database is away: keep what was known
                if not failing:
                    logger.warning("users not reloaded, the last known roles hold: %s", error)
                failing = True
            else:
                failing = False
