"""Initial schema: facilities, keys, badges, the raw uplink archive, track chunks, events, audit.

On PostgreSQL ``uplinks`` (by ``day``) and ``track_chunks`` (by ``t_start``) are RANGE-partitioned
parents without partitions: ``app.db.partitions`` creates one partition per day on demand, and
retention drops whole expired partitions. Their primary keys include the partition key, as
PostgreSQL requires. On SQLite the same tables are plain tables with the same keys and indexes.

Revision ID: 0001
Revises:
Create Date: 2026-12-12 05:08:13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def _ts(name: str, nullable: bool) -> sa.Column:  # type: ignore[type-arg]
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    op.create_table(
        "facilities",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("origin_lat", sa.Float(), nullable=True),
        sa.Column("origin_lon", sa.Float(), nullable=True),
        sa.Column("origin_alt_m", sa.Float(), nullable=False),
        sa.Column("timezone", sa.String(length=64), nullable=False),
        sa.Column("accuracy_target_m", sa.Float(), nullable=False),
        sa.Column("offline_timeout_s", sa.Integer(), nullable=False),
        sa.Column("retention_days", sa.Integer(), nullable=False),
        _ts("created_at", False),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("name"),
    )
    op.create_table(
        "facility_applications",
        sa.Column("application_id", sa.String(length=200), nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("application_id"),
    )
    op.create_table(
        "api_keys",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=True),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("prefix", sa.String(length=16), nullable=False),
        sa.Column("secret_hash", sa.String(length=128), nullable=False),
        _ts("created_at", False),
        _ts("revoked_at", True),
        _ts("last_used_at", True),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("secret_hash"),
    )
    op.create_table(
        "badges",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("dev_eui", sa.String(length=16), nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=False),
        sa.Column("display_name", sa.String(length=200), nullable=True),
        sa.Column("wearer", sa.String(length=200), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("network", sa.String(length=16), nullable=True),
        sa.Column("application_id", sa.String(length=200), nullable=True),
        _ts("first_seen_at", False),
        _ts("last_uplink_at", True),
        sa.Column("battery_pct", sa.Integer(), nullable=True),
        sa.Column("firmware", sa.Integer(), nullable=True),
        sa.Column("temperature_c", sa.Integer(), nullable=True),
        _ts("last_fix_at", True),
        _ts("position_time", True),
        sa.Column("position_lat", sa.Float(), nullable=True),
        sa.Column("position_lon", sa.Float(), nullable=True),
        sa.Column("position_accuracy_m", sa.Float(), nullable=True),
        sa.Column("position_heading_deg", sa.Float(), nullable=True),
        sa.Column("filter_state", sa.LargeBinary(), nullable=True),
        sa.Column("filter_time_s", sa.Float(), nullable=True),
        sa.Column("filter_t0", sa.BigInteger(), nullable=True),
        sa.Column("filter_summary", sa.JSON(), nullable=True),
        sa.Column("downlink_push_url", sa.Text(), nullable=True),
        sa.Column("downlink_api_key", sa.Text(), nullable=True),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("dev_eui"),
    )
    op.create_index("ix_badges_facility_id", "badges", ["facility_id"])

    # Raw archive. BIGSERIAL id on PostgreSQL (SQLite has no autoincrement for composite keys: the
    # model's default supplies ids there); the key is (id, day) because a partitioned table's
    # unique constraints must contain the partition key.
    postgresql = op.get_bind().dialect.name == "postgresql"
    op.create_table(
        "uplinks",
        sa.Column("id", sa.BigInteger(), autoincrement=postgresql, nullable=False),
        sa.Column("day", sa.Date(), nullable=False),
        sa.Column("badge_id", sa.Integer(), nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=False),
        sa.Column("network", sa.String(length=16), nullable=False),
        _ts("received_at", False),
        sa.Column("f_cnt", sa.BigInteger(), nullable=True),
        sa.Column("f_port", sa.Integer(), nullable=True),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.Column("raw", sa.JSON(), nullable=False),
        sa.Column("radio", sa.JSON(), nullable=True),
        sa.Column("dedup_key", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("t0", sa.BigInteger(), nullable=True),
        sa.Column("t_end", sa.Float(), nullable=True),
        sa.ForeignKeyConstraint(["badge_id"], ["badges.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", "day"),
        sa.UniqueConstraint("dedup_key", "day", name="uq_uplinks_dedup_day"),
        postgresql_partition_by="RANGE (day)",
    )
    op.create_index("ix_uplinks_badge_t0", "uplinks", ["badge_id", "t0"])
    op.create_index("ix_uplinks_facility_status_received", "uplinks", ["facility_id", "status", "received_at"])

    op.create_table(
        "track_chunks",
        sa.Column("badge_id", sa.Integer(), nullable=False),
        _ts("t_start", False),
        sa.Column("uplink_id", sa.BigInteger(), nullable=False),
        _ts("t_end", False),
        sa.Column("n_points", sa.Integer(), nullable=False),
        sa.Column("time_s", sa.LargeBinary(), nullable=False),
        sa.Column("lat_deg", sa.LargeBinary(), nullable=False),
        sa.Column("lon_deg", sa.LargeBinary(), nullable=False),
        sa.Column("heading_deg", sa.LargeBinary(), nullable=False),
        sa.Column("accuracy_m", sa.LargeBinary(), nullable=False),
        sa.Column("state_after", sa.LargeBinary(), nullable=False),
        sa.Column("events", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(["badge_id"], ["badges.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("badge_id", "t_start", "uplink_id"),
        postgresql_partition_by="RANGE (t_start)",
    )
    op.create_index("ix_track_chunks_t_start", "track_chunks", ["t_start"])

    op.create_table(
        "network_events",
        sa.Column("id", BigId, autoincrement=True, nullable=False),
        sa.Column("network", sa.String(length=16), nullable=False),
        sa.Column("event", sa.String(length=32), nullable=False),
        sa.Column("dev_eui", sa.String(length=16), nullable=True),
        sa.Column("facility_id", sa.Integer(), nullable=True),
        _ts("received_at", False),
        sa.Column("raw", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_network_events_dev_eui_received", "network_events", ["dev_eui", "received_at"])

    op.create_table(
        "audit_log",
        sa.Column("id", BigId, autoincrement=True, nullable=False),
        _ts("at", False),
        sa.Column("key_id", sa.Integer(), nullable=True),
        sa.Column("facility_id", sa.Integer(), nullable=True),
        sa.Column("action", sa.String(length=32), nullable=False),
        sa.Column("badge", sa.String(length=16), nullable=True),
        _ts("range_start", True),
        _ts("range_end", True),
        sa.Column("detail", sa.JSON(), nullable=True),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_audit_log_facility_at", "audit_log", ["facility_id", "at"])


def downgrade() -> None:
    # Dropping a partitioned parent drops its partitions too.
    for table in ("audit_log", "network_events", "track_chunks", "uplinks", "badges", "api_keys",
                  "facility_applications", "facilities"):
        op.drop_table(table)
