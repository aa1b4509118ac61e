"""The station's database from the shell: the ``--data-dir`` and ``--database-url`` options of
a command and one transaction on the database they name (migrated first)."""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from control_core.errors import ParameterError

if TYPE_CHECKING:
    from sqlalchemy.orm import Session


def add_database_options(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--data-dir", type=Path, help="data directory of the station (default: FES_DATA_DIR)"
    )
    command.add_argument(
        "--database-url",
        help="SQLAlchemy URL of the database (default: FES_DATABASE_URL, else data-dir's SQLite)",
    )


@contextmanager
def station_database(args: argparse.Namespace) -> Iterator[Session]:
    """One transaction on the station's database (migrated first), committed on success; bad
    settings are a ParameterError naming the option."""
    from pydantic import ValidationError

    from server.db import make_engine, make_session_factory, migrate
    from server.settings import settings_from_cli

    try:
        settings = settings_from_cli({"data_dir": args.data_dir, "database_url": args.database_url})
    except ValidationError as error:
        first = error.errors()[0]
        field = ".".join(str(part) for part in first["loc"]) or "settings"
        raise ParameterError(f"--{field.replace('_', '-')}", first["msg"]) from None
    migrate(settings.database_url)
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine).begin() as db:
            yield db
    finally:
        engine.dispose()
