"""The clinician's range of motion on a stimulation set-up (docs/physiological-bounds.md).

Two nullable columns of ``stimulation_setups``, ``angle_min_rad`` and ``angle_max_rad``: both
absent (no range of motion: the model's safe range applies) or a range around the rest angle 0.
Saved set-ups get neither. SQLite cannot add a table constraint to an existing table, so there
the rule is the second column's own CHECK (it may name the first); PostgreSQL gets it as a
table constraint of the same name.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17 18:00:00+00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TABLE = "stimulation_setups"
CONSTRAINT = "ck_stimulation_setups_range_of_motion_contains_rest"
RULE = (
    "(angle_min_rad IS NULL AND angle_max_rad IS NULL) OR (angle_min_rad < 0 AND angle_max_rad > 0)"
)
"""As ``server.db.models.RANGE_OF_MOTION_RULE`` was when this revision was written."""


def upgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.add_column(TABLE, sa.Column("angle_min_rad", sa.Double(), nullable=True))
        op.add_column(TABLE, sa.Column("angle_max_rad", sa.Double(), nullable=True))
        op.create_check_constraint(op.f(CONSTRAINT), TABLE, RULE)
    else:
        op.execute(f"ALTER TABLE {TABLE} ADD COLUMN angle_min_rad DOUBLE")
        op.execute(
            f"ALTER TABLE {TABLE} ADD COLUMN angle_max_rad DOUBLE "
            f"CONSTRAINT {CONSTRAINT} CHECK ({RULE})"
        )


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.drop_constraint(op.f(CONSTRAINT), TABLE, type_="check")
    # angle_max_rad first: on SQLite it carries the CHECK that names angle_min_rad.
    op.execute(f"ALTER TABLE {TABLE} DROP COLUMN angle_max_rad")
    op.execute(f"ALTER TABLE {TABLE} DROP COLUMN angle_min_rad")
