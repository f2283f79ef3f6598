"""No-motion ("man down") alerts: the facility's limit, and each badge's last step and flag.

``facilities.no_motion_alert_s`` (0 = off, the default) is how long a wearer who has walked may
take no step before ``no_motion`` is raised; ``badges.last_step_at`` (badge time of the newest
step) and ``badges.no_motion_alerted`` (re-armed by the next step) are the engine's state
(app/alerts/engine.py).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-12 10:50:00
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
    with op.batch_alter_table("facilities") as batch:
        batch.add_column(sa.Column("no_motion_alert_s", sa.Integer(), nullable=False, server_default=sa.text("0")))
    with op.batch_alter_table("badges") as batch:
        batch.add_column(sa.Column("last_step_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("no_motion_alerted", sa.Boolean(), nullable=False, server_default=sa.text("false")))


def downgrade() -> None:
    with op.batch_alter_table("badges") as batch:
        batch.drop_column("no_motion_alerted")
        batch.drop_column("last_step_at")
    with op.batch_alter_table("facilities") as batch:
        batch.drop_column("no_motion_alert_s")
