"""Alembic is the only way tables are made: up to head, down to base, up again, on both backends;
the migrated schema equals the models; the migrations run from any working directory."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Constraint, Index, inspect, text
from sqlalchemy.engine import URL
from sqlalchemy.exc import OperationalError

from server.db import MigrationError, alembic_config, make_engine, migrate
from server.db.base import Base
from tests.server.db_tables import table_names
from tests.server.loopback import free_port

REPO_ROOT = Path(__file__).resolve().parents[2]
APP_TABLES = {
    "users",
    "subjects",
    "stimulation_setups",
    "stimulation_channel_limits",
    "active_stimulation_setups",
    "lambda_calibrations",
    "active_calibrations",
    "model_identifications",
    "active_identifications",
    "reference_profiles",
    "sessions",
    "recording_chunks",
    "emg_chunks",
    "events",
    "audit_log",
}
POSTGRES_IDENTIFIER_LIMIT = 63


def _scripts() -> ScriptDirectory:
    return ScriptDirectory.from_config(alembic_config("sqlite:///unused.sqlite3"))


def _head() -> str:
    """The newest revision, as the migration scripts say (there is one: see below)."""
    [head] = _scripts().get_heads()
    return head


def _revision(url: URL) -> str | None:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def test_models_cover_exactly_the_apptable_names() -> None:
    assert set(Base.metadata.tables) == APP_TABLES


def test_the_migrations_are_one_line_from_a_single_base_to_a_single_head() -> None:
    scripts = _scripts()
    assert len(scripts.get_heads()) == 1
    assert len(scripts.get_bases()) == 1
    # Newest first: each revision revises the next one, the oldest revises nothing.
    revisions = list(scripts.walk_revisions())
    assert [r.down_revision for r in revisions] == [r.revision for r in revisions[1:]] + [None]


def test_upgrade_downgrade_upgrade(database_url: URL) -> None:
    migrate(database_url)
    assert table_names(database_url) == APP_TABLES | {"alembic_version"}
    assert _revision(database_url) == _head()

    command.downgrade(alembic_config(database_url), "base")
    assert table_names(database_url) == {"alembic_version"}
    assert _revision(database_url) is None

    migrate(database_url)
    assert table_names(database_url) == APP_TABLES | {"alembic_version"}
    assert _revision(database_url) == _head()


def test_emg_revision_down_and_up(database_url: URL) -> None:
    """0002 alone: down to 0001 drops only ``emg_chunks`` (and its trigger), up adds it back,
    and its saved rows are immutable for raw SQL too."""
    migrate(database_url)
    command.downgrade(alembic_config(database_url), "0001")
    assert table_names(database_url) == APP_TABLES - {"emg_chunks"} | {"alembic_version"}
    assert _revision(database_url) == "0001"
    command.upgrade(alembic_config(database_url), "0002")
    assert table_names(database_url) == APP_TABLES | {"alembic_version"}
    assert _revision(database_url) == "0002"
    engine = make_engine(database_url)
    try:
        columns = {column["name"] for column in inspect(engine).get_columns("emg_chunks")}
        assert columns == {
            "id",
            "session_id",
            "sequence",
            "first_tick",
            "tick_count",
            "channel_count",
            "samples_per_frame",
            "sample_rate_hz",
            "payload",
            "created_at",
        }
        trigger = (
            "SELECT count(*) FROM pg_trigger WHERE tgname = 'trg_emg_chunks_immutable'"
            if engine.dialect.name == "postgresql"
            else "SELECT count(*) FROM sqlite_master WHERE name = 'trg_emg_chunks_no_update'"
        )
        with engine.connect() as connection:
            assert connection.execute(text(trigger)).scalar() == 1
    finally:
        engine.dispose()


def test_migrated_schema_matches_the_models(database_url: URL) -> None:
    migrate(database_url)
    engine = make_engine(database_url)
    try:
        with engine.connect() as connection:
            differences = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    finally:
        engine.dispose()
    assert differences == []


def test_migrate_is_idempotent(sqlite_url: URL) -> None:
    migrate(sqlite_url)
    migrate(sqlite_url)
    assert _revision(sqlite_url) == _head()


def test_every_constraint_and_index_is_named_within_postgres_limits() -> None:
    names: list[str] = []
    for table in Base.metadata.tables.values():
        items: list[Constraint | Index] = [*table.constraints, *table.indexes]
        for item in items:
            assert item.name is not None, f"unnamed {type(item).__name__} on {table.name}"
            names.append(str(item.name))
    assert max(len(name) for name in names) <= POSTGRES_IDENTIFIER_LIMIT
    assert len(names) == len(set(names))


def test_migrate_works_from_any_working_directory(
    sqlite_url: URL, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    migrate(sqlite_url)
    assert table_names(sqlite_url) == APP_TABLES | {"alembic_version"}
    assert list(elsewhere.iterdir()) == []


def test_alembic_ini_reads_the_url_from_settings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # What `alembic -c alembic.ini upgrade head` does, from a directory that is not the repo.
    data_dir = tmp_path / "data"
    monkeypatch.setenv("FES_DATA_DIR", str(data_dir))
    monkeypatch.delenv("FES_DATABASE_URL", raising=False)
    monkeypatch.chdir(tmp_path)
    command.upgrade(Config(str(REPO_ROOT / "alembic.ini")), "head")
    database = data_dir / "fes-station.sqlite3"
    assert database.is_file()
    url = URL.create("sqlite", database=str(database))
    assert table_names(url) == APP_TABLES | {"alembic_version"}


def test_a_failed_migration_is_one_line_naming_the_database_but_not_its_password() -> None:
    port = free_port()  # nothing listens there
    url = URL.create(
        "postgresql+psycopg", "station", "s3cret-pw", "127.0.0.1", port, database="fes"
    )
    with pytest.raises(MigrationError) as failed:
        migrate(url)
    message = str(failed.value)
    assert message.startswith(
        f"the database postgresql+psycopg://station:***@127.0.0.1:{port}/fes could not be "
        "migrated to head: OperationalError: "
    )
    assert "\n" not in message
    assert "s3cret-pw" not in message
    assert isinstance(failed.value.__cause__, OperationalError)
