"""Network-server conformance: simulated uplinks per facility, TTS downlinks over MQTT.

``facilities.process_simulated_uplinks`` (default false): whether uplinks the network server
marks as simulated (The Things Stack's console *Simulate uplink*) are processed into the live
state; otherwise they are archived apart with status ``simulated``. ``badges.downlink_mqtt_topic``:
the device's ``v3/{app}[@{tenant}]/devices/{dev}/down/push`` topic, learnt from its uplinks over
The Things Stack's MQTT server, where there is no ``X-Downlink-Push`` URL.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-18 01:20:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("facilities") as batch:
        batch.add_column(
            sa.Column("process_simulated_uplinks", sa.Boolean(), nullable=False, server_default=sa.text("false"))
        )
    with op.batch_alter_table("badges") as batch:
        batch.add_column(sa.Column("downlink_mqtt_topic", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("badges") as batch:
        batch.drop_column("downlink_mqtt_topic")
    with op.batch_alter_table("facilities") as batch:
        batch.drop_column("process_simulated_uplinks")
