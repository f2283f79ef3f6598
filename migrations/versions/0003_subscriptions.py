"""Subscriptions: delivery lease and bookkeeping columns for the webhook worker.

``leased_until`` is the claim of one worker process (app/notify/webhooks/worker.py): a subscription is
delivered by one worker at a time without holding a database transaction open during the HTTP
call. ``updated_at`` and ``last_success_at`` are shown by ``GET /subscriptions``.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-12 07:55:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("subscriptions") as batch:
        batch.add_column(sa.Column("leased_until", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("last_success_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("updated_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("subscriptions") as batch:
        for column in ("updated_at", "last_success_at", "leased_until"):
            batch.drop_column(column)
