"""Badges: when the backend last asked the badge for a GNSS fix (GNSS on demand).

``fix_requested_at`` (reception time of the uplink that triggered the request) rate-limits the
requests per badge (``BADGETRACK_FIX_REQUEST_INTERVAL_S``; app/pipeline/gnss_on_demand.py).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-12 10:10:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("badges") as batch:
        batch.add_column(sa.Column("fix_requested_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("badges") as batch:
        batch.drop_column("fix_requested_at")
