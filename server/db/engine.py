"""Engine and session factories: SQLite (WAL, foreign keys on) or PostgreSQL via psycopg 3."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

from server.private_files import narrow, private_file

# How long a SQLite writer waits for another connection's write lock before failing.
SQLITE_BUSY_TIMEOUT_MS = 15_000


def _configure_sqlite_connection(dbapi_connection: Any, _connection_record: Any) -> None:
    """Per-connection SQLite settings (they are not stored in the database file)."""
    cursor = dbapi_connection.cursor()
    try:
        # SQLite ignores foreign keys unless told otherwise, on every connection.
        cursor.execute("PRAGMA foreign_keys = ON")
        # WAL: readers (the API) do not block the recorder's writes and vice versa.
        cursor.execute("PRAGMA journal_mode = WAL")
        # FULL syncs the WAL at every commit, so a committed recording chunk survives a power
        # cut, not only a process crash (NORMAL would only guarantee the latter).
        cursor.execute("PRAGMA synchronous = FULL")
        cursor.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
    finally:
        cursor.close()


def _private_sqlite_file(url: URL) -> None:
    """The database file of ``url`` made private (0600) before SQLite opens it: SQLite gives
    its journal files (``-wal``, ``-shm``) the mode of the database file. A database in a
    directory that does not exist is left to SQLite to refuse."""
    if url.database in (None, "", ":memory:") or url.database.startswith("file:"):
        return
    path = Path(url.database)
    if path.parent.is_dir():
        private_file(path)
        for journal in (path.with_name(path.name + suffix) for suffix in ("-wal", "-shm")):
            if journal.exists():
                narrow(journal)


def make_engine(url: str | URL, *, echo: bool = False) -> Engine:
    """An engine for ``url`` (``sqlite:///path`` or ``postgresql+psycopg://…``); a SQLite
    file is private to the station's account (``server.private_files``)."""
    url = make_url(url)
    if url.get_backend_name() == "sqlite":
        _private_sqlite_file(url)
        engine = create_engine(
            url,
            echo=echo,
            # The recorder thread and the API's worker threads share the pool.
            connect_args={"check_same_thread": False},
        )
        event.listen(engine, "connect", _configure_sqlite_connection)
        return engine
    if url.get_backend_name() == "postgresql":
        if url.get_driver_name() != "psycopg":
            raise ValueError(
                f"unsupported PostgreSQL driver {url.get_driver_name()!r}; "
                "use a postgresql+psycopg:// URL (psycopg 3)"
            )
        # pre_ping: a clinic database server may restart while the station keeps running.
        return create_engine(url, echo=echo, pool_pre_ping=True)
    raise ValueError(f"unsupported database {url.get_backend_name()!r}; use SQLite or PostgreSQL")


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """A factory of sync ORM sessions bound to ``engine``.

    ``expire_on_commit=False`` keeps loaded rows readable after the commit that saved them
    (an endpoint returns the row it just created).
    """
    return sessionmaker(bind=engine, expire_on_commit=False)
