"""The tables a database holds, read through a connection of the test's own."""

from __future__ import annotations

from sqlalchemy import inspect
from sqlalchemy.engine import URL

from server.db import make_engine


def table_names(url: URL) -> set[str]:
    """The names of the tables in the database at ``url``."""
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()
