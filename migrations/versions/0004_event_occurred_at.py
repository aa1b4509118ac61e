"""Events: ``occurred_at``, the UTC wall time an event happened (docs/live-stream.md).

Each event's ``t_s`` is session time (seconds since the session's runtime started); the new
nullable column holds the UTC wall time of the same instant, derived from one clock reading
taken when the session's runtime began. Events saved before this revision have none (NULL).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17 18:00:00+00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TABLE = "events"
COLUMN = "occurred_at"


def upgrade() -> None:
    # A plain ALTER TABLE on both backends: rebuilding the table would drop the trigger that
    # keeps its rows immutable.
    op.add_column(TABLE, sa.Column(COLUMN, sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    op.drop_column(TABLE, COLUMN)
