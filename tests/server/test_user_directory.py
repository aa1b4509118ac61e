"""The user directory: what token-only authentication knows of users, and how it follows the
database (reload at start and periodically, every database-backed request, login, deactivation)
and keeps the last known state while the database is away."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from server.api import create_app
from server.db import make_engine, make_session_factory, repository
from server.db.models import User
from server.passwords import hash_password
from server.security import Role
from server.services.user_directory import KnownUser, UserDirectory
from tests.server.api_settings import PASSWORD, settings_for
from tests.server.loopback import free_port
from tests.waiting import wait_until

RELOAD_S = 0.05
"""A short reload interval, so that the test sees reloads quickly."""


@pytest.fixture
def directory(session_factory: sessionmaker[Session], clinician: User) -> Iterator[UserDirectory]:
    """A directory loaded once the clinician exists, reloading every :data:`RELOAD_S`."""
    users = UserDirectory(session_factory, reload_interval_s=RELOAD_S)
    users.reload()
    yield users.start()
    users.stop()


def test_a_reload_sees_every_user_and_a_later_deactivation(
    directory: UserDirectory, clinician: User, session_factory: sessionmaker[Session]
) -> None:
    assert directory.get("therapist") == KnownUser(
        clinician.id, "therapist", Role.CLINICIAN, True, 0
    )
    assert directory.get("nobody") is None
    with session_factory.begin() as db:
        admin = repository.create_user(
            db,
            username="boss",
            hashed_password=hash_password(PASSWORD),
            role=Role.ADMIN,
            actor=None,
        )
        # Deactivated in the database directly (e.g. by the CLI): the next reload sees it.
        repository.deactivate_user(db, db.get_one(User, clinician.id), admin)
    wait_until(lambda: directory.get("boss") is not None, what="the reload to see the new user")
    wait_until(
        lambda: (
            directory.get("therapist")
            # Deactivation revokes the tokens issued before it: a new token generation.
            == KnownUser(clinician.id, "therapist", Role.CLINICIAN, False, 1)
        ),
        what="the reload to see the deactivation",
    )


def test_the_last_known_users_hold_while_the_database_is_away(
    clinician: User, session_factory: sessionmaker[Session]
) -> None:
    # A database that refuses every connection (nothing listens on the port).
    gone = make_engine(f"postgresql+psycopg://nobody:x@127.0.0.1:{free_port()}/gone")
    directory = UserDirectory(make_session_factory(gone), reload_interval_s=RELOAD_S)
    with session_factory() as db:
        directory.remember(db.get_one(User, clinician.id))
    try:
        with pytest.raises(Exception, match="Connection refused"):
            directory.reload()
    finally:
        gone.dispose()
    assert directory.get("therapist") == KnownUser(
        clinician.id, "therapist", Role.CLINICIAN, True, 0
    )
    directory.forget("therapist")
    assert directory.get("therapist") is None


def test_database_backed_requests_and_logins_refresh_the_directory(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'fes.sqlite3'}"
    app = create_app(settings_for(tmp_path, url))
    with TestClient(app) as client:
        factory = app.state.session_factory
        with factory.begin() as db:
            user = repository.create_user(
                db,
                username="late",
                hashed_password=hash_password(PASSWORD),
                role=Role.VIEWER,
                actor=None,
            )
        directory: UserDirectory = app.state.users
        assert directory.get("late") is None  # created after the start's reload
        login = client.post("/api/v1/auth/token", data={"username": "late", "password": PASSWORD})
        headers = {"Authorization": f"Bearer {login.json()['access_token']}"}
        assert directory.get("late") == KnownUser(user.id, "late", Role.VIEWER, True, 0)
        # Changed in the database behind the server's back: the next database-backed request
        # of that user updates the directory, and the token-only routes follow it at once.
        with factory.begin() as db:
            db.get_one(User, user.id).is_active = False
        assert client.get("/api/v1/auth/me", headers=headers).status_code == 401
        assert directory.get("late") == KnownUser(user.id, "late", Role.VIEWER, False, 0)
        stop = client.post("/api/v1/station/emergency-stop", headers=headers)
        assert stop.status_code == 401
        assert "deactivated" in stop.json()["detail"]
