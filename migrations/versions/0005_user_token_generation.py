"""Users' token generation: ``users.token_generation``, counted up whenever a user's tokens must
stop working (a password change or reset, a deactivation), and carried in every access token
(docs/architecture.md).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17 17:45:00+00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("users") as users:
        users.add_column(
            sa.Column("token_generation", sa.Integer(), nullable=False, server_default="0")
        )


def downgrade() -> None:
    with op.batch_alter_table("users") as users:
        users.drop_column("token_generation")
