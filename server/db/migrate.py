"""Schema migrations, run programmatically: Alembic is the only thing that creates tables."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy.engine import URL, make_url

from server.db.engine import make_engine

# migrations/ sits at the repository root next to server/ (docs/architecture.md); resolved from this
# file, not the working directory, so that migrate() works from any cwd.
MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"


def alembic_config(url: str | URL) -> Config:
    """An Alembic configuration for ``url`` that needs no ``alembic.ini``.

    The URL travels in ``config.attributes`` (read by ``migrations/env.py``) rather than in
    ``sqlalchemy.url``, where ConfigParser would choke on a "%" in an encoded password.
    """
    if not (MIGRATIONS_DIR / "env.py").is_file():
        raise FileNotFoundError(
            f"Alembic migrations not found at {MIGRATIONS_DIR}; install FES Station from its "
            "source tree (pip install -e .)"
        )
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR).replace("%", "%%"))
    config.attributes["database_url"] = make_url(url).render_as_string(hide_password=False)
    return config


class MigrationError(RuntimeError):
    """The database could not be migrated; the message is one line naming the database (its
    password hidden) and the cause, which is chained."""


def migrate(url: str | URL, revision: str = "head") -> None:
    """Upgrade the database at ``url`` to ``revision`` (default: the newest schema); any
    failure (unreachable, a revision this code does not know, a failing step) is a
    :class:`MigrationError`."""
    engine = make_engine(url)
    try:
        # One connection and one transaction: on PostgreSQL a failed migration leaves nothing
        # half-applied (DDL is transactional there).
        with engine.begin() as connection:
            config = alembic_config(url)
            config.attributes["connection"] = connection
            command.upgrade(config, revision)
    except Exception as error:
        # The first line only: a driver's message goes on with the SQL and a link.
        lines = str(error).strip().splitlines()
        cause = type(error).__name__ + (f": {lines[0]}" if lines else "")
        database = make_url(url).render_as_string(hide_password=True)
        raise MigrationError(
            f"the database {database} could not be migrated to {revision}: {cause}"
        ) from error
    finally:
        engine.dispose()
