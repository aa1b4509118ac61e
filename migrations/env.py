"""Alembic environment for FES Station.

Where the database URL comes from, first match wins:
1. ``config.attributes["connection"]``: an open connection (``server.db.migrate`` and tests);
2. ``config.attributes["database_url"]``: a URL (``server.db.migrate.alembic_config``);
3. ``server.settings.Settings().database_url``: FES_DATABASE_URL, else the SQLite file in
   FES_DATA_DIR (the ``alembic`` command line).
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy.engine import Connection

from server.db.base import Base
from server.db.engine import make_engine

# Imported for its side effect: it registers every table on Base.metadata for autogenerate.
from server.db import models  # noqa: F401  # isort: skip

config = context.config

if config.config_file_name is not None and config.attributes.get("connection") is None:
    # Only the command line configures logging; the server keeps its own logging set-up.
    fileConfig(config.config_file_name, disable_existing_loggers=False)


def _database_url() -> str:
    url = config.attributes.get("database_url")
    if url is None:
        from server.settings import Settings  # noqa: PLC0415 (reads the environment only here)

        url = Settings().database_url
    return url


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        # SQLite cannot ALTER most constraints; batch mode rebuilds the table instead.
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )


def run_migrations_offline() -> None:
    """Emit the SQL script (``alembic upgrade head --sql``) without connecting."""
    url = _database_url()
    context.configure(
        url=url,
        target_metadata=Base.metadata,
        literal_binds=True,
        render_as_batch=url.startswith("sqlite"),
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Run the migrations on a shared connection or on a new engine."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = make_engine(_database_url())
    try:
        with engine.connect() as new_connection:
            _configure(new_connection)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
