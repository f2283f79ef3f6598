"""Alerts: geofences, per-badge geofence state, alerts, outgoing alert webhook subscriptions.

Also the alert state of ``badges`` (offline due time and reported flags, low-battery flag) and
``facilities.geofence_version`` (the ingest's fence cache key).

Alerts are few (events, not points): plain tables on both backends, indexed for "a facility's
alerts, newest first" and "a badge's alerts". Subscriptions deliver alerts in id order with a
cursor each (no per-delivery rows: a failing endpoint holds back only its own subscription).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12 07:50:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def _ts(name: str, nullable: bool) -> sa.Column:  # type: ignore[type-arg]
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    op.add_column("facilities", sa.Column("geofence_version", sa.Integer(), server_default=sa.text("0"), nullable=False))
    op.add_column("badges", _ts("offline_due_at", True))
    op.add_column("badges", sa.Column("offline_alerted", sa.Boolean(), server_default=sa.text("false"), nullable=False))
    op.add_column("badges", sa.Column("low_battery_alerted", sa.Boolean(), server_default=sa.text("false"),
                                      nullable=False))
    op.create_index("ix_badges_offline_due", "badges", ["offline_alerted", "offline_due_at"])
    op.create_table(
        "geofences",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("geometry", sa.JSON(), nullable=False),
        _ts("created_at", False),
        _ts("updated_at", False),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_geofences_facility_id", "geofences", ["facility_id"])
    op.create_table(
        "badge_geofence_state",
        sa.Column("badge_id", sa.Integer(), nullable=False),
        sa.Column("geofence_id", sa.Integer(), nullable=False),
        sa.Column("inside", sa.Boolean(), nullable=False),
        _ts("since", False),
        sa.ForeignKeyConstraint(["badge_id"], ["badges.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["geofence_id"], ["geofences.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("badge_id", "geofence_id"),
    )
    op.create_table(
        "alerts",
        sa.Column("id", BigId, autoincrement=True, nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=False),
        sa.Column("badge_id", sa.Integer(), nullable=False),
        sa.Column("type", sa.String(length=32), nullable=False),
        sa.Column("geofence_id", sa.Integer(), nullable=True),
        _ts("time", False),
        _ts("created_at", False),
        sa.Column("details", sa.JSON(), nullable=True),
        _ts("acknowledged_at", True),
        sa.Column("acknowledged_key_id", sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["badge_id"], ["badges.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["geofence_id"], ["geofences.id"], ondelete="SET NULL"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_alerts_facility_id", "alerts", ["facility_id", "id"])
    op.create_index("ix_alerts_badge_id", "alerts", ["badge_id", "id"])
    op.create_table(
        "subscriptions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=False),
        sa.Column("url", sa.Text(), nullable=False),
        sa.Column("secret", sa.Text(), nullable=False),
        sa.Column("types", sa.JSON(), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("cursor", sa.BigInteger(), nullable=False),
        sa.Column("failures", sa.Integer(), nullable=False),
        _ts("next_attempt_at", True),
        sa.Column("last_error", sa.Text(), nullable=True),
        _ts("created_at", False),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_subscriptions_facility_id", "subscriptions", ["facility_id"])


def downgrade() -> None:
    for table in ("subscriptions", "alerts", "badge_geofence_state", "geofences"):
        op.drop_table(table)
    op.drop_index("ix_badges_offline_due", table_name="badges")
    with op.batch_alter_table("badges") as batch:
        for column in ("low_battery_alerted", "offline_alerted", "offline_due_at"):
            batch.drop_column(column)
    with op.batch_alter_table("facilities") as batch:
        batch.drop_column("geofence_version")
