"""Evacuations and their muster record; facility basemaps (tile server, site plan).

``evacuations`` (one per ``POST /facilities/{id}/evacuate``, ended by ``POST
/evacuations/{id}/end``) and ``evacuation_events`` (each badge's muster status as it changed:
app/evacuations/); ``facility_basemaps`` (what the control room draws under the badges:
app/api/routers/basemap.py). The geofence kind ``muster`` needs no schema change.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-18 01:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def _ts(name: str, nullable: bool) -> sa.Column:  # type: ignore[type-arg]
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    op.create_table(
        "evacuations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("facility_id", sa.Integer(), nullable=False),
        _ts("started_at", False),
        sa.Column("started_key_id", sa.Integer(), nullable=True),
        _ts("ended_at", True),
        sa.Column("ended_key_id", sa.Integer(), nullable=True),
        sa.Column("queued", sa.Integer(), nullable=False),
        sa.Column("unreached", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_evacuations_facility_id", "evacuations", ["facility_id", "id"])
    op.create_table(
        "evacuation_events",
        sa.Column("id", BigId, autoincrement=True, nullable=False),
        sa.Column("evacuation_id", sa.Integer(), nullable=False),
        sa.Column("dev_eui", sa.String(length=16), nullable=False),
        _ts("time", False),
        sa.Column("status", sa.String(length=16), nullable=False),
        _ts("position_time", True),
        sa.Column("lat", sa.Float(), nullable=True),
        sa.Column("lon", sa.Float(), nullable=True),
        sa.Column("accuracy_m", sa.Float(), nullable=True),
        sa.ForeignKeyConstraint(["evacuation_id"], ["evacuations.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_evacuation_events_evacuation_id", "evacuation_events", ["evacuation_id", "id"])
    op.create_table(
        "facility_basemaps",
        sa.Column("facility_id", sa.Integer(), nullable=False),
        sa.Column("tile_url", sa.Text(), nullable=True),
        sa.Column("tile_attribution", sa.Text(), nullable=True),
        sa.Column("plan_image", sa.LargeBinary(), nullable=True),
        sa.Column("plan_content_type", sa.String(length=32), nullable=True),
        sa.Column("plan_south", sa.Float(), nullable=True),
        sa.Column("plan_west", sa.Float(), nullable=True),
        sa.Column("plan_north", sa.Float(), nullable=True),
        sa.Column("plan_east", sa.Float(), nullable=True),
        _ts("updated_at", False),
        sa.ForeignKeyConstraint(["facility_id"], ["facilities.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("facility_id"),
    )


def downgrade() -> None:
    op.drop_table("facility_basemaps")
    op.drop_index("ix_evacuation_events_evacuation_id", table_name="evacuation_events")
    op.drop_table("evacuation_events")
    op.drop_index("ix_evacuations_facility_id", table_name="evacuations")
    op.drop_table("evacuations")
