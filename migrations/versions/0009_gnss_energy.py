"""GNSS energy: a facility's badge battery and daily downlink budget, each badge's GNSS policy.

``facilities.battery_capacity_mah`` (default 1000, docs/energy.md) is the cell the facility's
badges carry, for their battery-days estimate (``GET /badges/{dev_eui}/energy``);
``facilities.daily_downlink_budget`` (default 10, The Things Network's fair use) bounds the
downlinks the GNSS interval policy sends a badge in any 24 h; ``badges.gnss_policy_state`` is
that policy's state between uplinks (``BADGETRACK_GNSS_POLICY=interval``, fusion.gnss_policy).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-18 01:15:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("facilities") as batch:
        batch.add_column(sa.Column("battery_capacity_mah", sa.Float(), nullable=False, server_default=sa.text("1000")))
        batch.add_column(sa.Column("daily_downlink_budget", sa.Integer(), nullable=False, server_default=sa.text("10")))
    with op.batch_alter_table("badges") as batch:
        batch.add_column(sa.Column("gnss_policy_state", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("badges") as batch:
        batch.drop_column("gnss_policy_state")
    with op.batch_alter_table("facilities") as batch:
        batch.drop_column("daily_downlink_budget")
        batch.drop_column("battery_capacity_mah")
