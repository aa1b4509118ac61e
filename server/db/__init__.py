"""Persistence (docs/architecture.md): models, engine and session factories, migrations, and the
services that own the versioning, audit and recording rules."""

from server.db.engine import make_engine, make_session_factory
from server.db.migrate import MigrationError, alembic_config, migrate

__all__ = ["MigrationError", "alembic_config", "make_engine", "make_session_factory", "migrate"]
