"""Device conflicts: raw uplinks archived without a badge.

An uplink whose DevEUI is a badge of another facility than the one its network-server
application (or ingest key) claims it for is a conflict (app/pipeline/ownership.py): it is archived
with status ``conflict`` in the claiming facility and processed into no badge, so ``uplinks.badge_id``
may be NULL, and ``uplinks.dev_eui`` (NULL for every other row: their badge says it) names the
device.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18 01:25:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("uplinks") as batch:
        batch.alter_column("badge_id", existing_type=sa.Integer(), nullable=True)
        batch.add_column(sa.Column("dev_eui", sa.String(length=16), nullable=True))


def downgrade() -> None:
    op.execute("DELETE FROM uplinks WHERE badge_id IS NULL")
    with op.batch_alter_table("uplinks") as batch:
        batch.drop_column("dev_eui")
        batch.alter_column("badge_id", existing_type=sa.Integer(), nullable=False)
