"""A facility's badge battery capacity, for the energy estimate of each badge.

``facilities.battery_capacity_mah`` (default 1000, docs/energy.md) is the cell the facility's
badges carry; ``GET /badges/{dev_eui}/energy`` turns a badge's archived activity into battery days
with it (fusion.energy).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18 01:15:00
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
    with op.batch_alter_table("facilities") as batch:
        batch.add_column(sa.Column("battery_capacity_mah", sa.Float(), nullable=False, server_default=sa.text("1000")))


def downgrade() -> None:
    with op.batch_alter_table("facilities") as batch:
        batch.drop_column("battery_capacity_mah")
