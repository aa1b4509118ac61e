"""Engine set-up per backend and the database URL the settings resolve to."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import pytest
from pydantic import ValidationError
from sqlalchemy import Engine, text
from sqlalchemy.engine import URL
from sqlalchemy.exc import IntegrityError

from server.db import make_engine, make_session_factory
from server.db.models import User
from server.settings import Settings, settings_from_cli

SECRET = "s" * 32


@pytest.fixture
def clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("FES_DATA_DIR", "FES_DATABASE_URL", "FES_SECRET_KEY", "FES_HTTP_PORT"):
        monkeypatch.delenv(name, raising=False)


def test_sqlite_connections_use_wal_and_foreign_keys(sqlite_url: URL) -> None:
    engine = make_engine(sqlite_url)
    try:
        with engine.connect() as connection:
            pragmas = {
                name: connection.execute(text(f"PRAGMA {name}")).scalar_one()
                for name in ("journal_mode", "foreign_keys", "synchronous", "busy_timeout")
            }
    finally:
        engine.dispose()
    # synchronous 2 = FULL.
    assert pragmas == {
        "journal_mode": "wal",
        "foreign_keys": 1,
        "synchronous": 2,
        "busy_timeout": 15000,
    }


def test_foreign_keys_are_enforced(engine: Engine) -> None:
    with engine.connect() as connection, pytest.raises(IntegrityError):
        connection.execute(
            text(
                "INSERT INTO sessions (subject_id, clinician_id, station_id, protocol, state, "
                "parameter_snapshot, created_at) "
                "VALUES (999, 999, 'a', '{}', 'created', '{}', CURRENT_TIMESTAMP)"
            )
        )


def test_datetimes_come_back_aware_in_utc(engine: Engine, clinician: User) -> None:
    with make_session_factory(engine)() as db:
        created_at = db.get_one(User, clinician.id).created_at
    assert isinstance(created_at, datetime)
    assert created_at.utcoffset() is not None
    assert created_at.utcoffset().total_seconds() == 0


@pytest.mark.usefixtures("clean_environment")
def test_default_database_is_sqlite_in_the_data_dir(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "var", secret_key=SECRET)
    assert settings.database_url == f"sqlite:///{tmp_path / 'var' / 'fes-station.sqlite3'}"


@pytest.mark.usefixtures("clean_environment")
def test_environment_and_cli_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FES_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("FES_SECRET_KEY", SECRET)
    monkeypatch.setenv("FES_HTTP_PORT", "9000")
    monkeypatch.setenv("FES_DATABASE_URL", "postgresql://clinic:pw@db.example/fes")
    assert Settings().http_port == 9000
    settings = settings_from_cli({"http_port": 9100, "viser_port": None})
    assert (settings.http_port, settings.viser_port) == (9100, 8080)
    # psycopg 3 is the PostgreSQL driver the project ships.
    assert settings.database_url == "postgresql+psycopg://clinic:pw@db.example/fes"
    assert "pw" not in repr(settings)


@pytest.mark.usefixtures("clean_environment")
@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"database_url": "mysql://x/y"}, "database_url"),
        ({"database_url": "sqlite://"}, "database_url"),
        ({"http_port": 0}, "http_port"),
        ({"http_port": 8080, "viser_port": 8080}, "viser_port"),
        ({"access_token_lifetime_s": 0}, "access_token_lifetime_s"),
        ({"secret_key": "short"}, "secret_key"),
        ({"no_such_option": 1}, "no_such_option"),
    ],
)
def test_invalid_settings_are_rejected(
    tmp_path: Path, overrides: dict[str, object], field: str
) -> None:
    with pytest.raises(ValidationError, match=field):
        settings_from_cli({"data_dir": tmp_path, "secret_key": SECRET, **overrides})


def test_postgres_needs_the_psycopg_driver() -> None:
    with pytest.raises(ValueError, match="psycopg"):
        make_engine("postgresql+pg8000://u@localhost/db")
