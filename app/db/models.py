"""The relational schema. Alembic migrations in ``migrations/`` create exactly this.

Scale shapes it (10,000 badges, a track point per step): a processed uplink is ONE row of
``track_chunks`` holding all its points as packed arrays, keyed (badge_id, t_start) so that "one
badge, one time range" is a single index range scan; on PostgreSQL ``uplinks`` and
``track_chunks`` are range-partitioned by day (see the migration). The badge row carries the
latest filter state and position, so ingesting an uplink in order never reads history.
"""

from __future__ import annotations

from datetime import date, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    Date,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy import text as sql_text
from sqlalchemy.engine import Dialect
from sqlalchemy.engine.default import DefaultExecutionContext
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

from app.common.time import as_utc

# BIGINT on PostgreSQL, INTEGER (the rowid alias, so it autoincrements) on SQLite.
BigId = BigInteger().with_variant(Integer(), "sqlite")


class UtcDateTime(TypeDecorator[datetime]):
    """``timestamptz`` on PostgreSQL; on SQLite (no time zones) stored as UTC, read back aware.

    SQLAlchemy's SQLite DateTime drops the offset and returns naive values; comparing those with
    aware ones raises, and a non-UTC value would sort wrongly as text. So every value is converted
    to UTC on the way in (naive input is taken as UTC) and tagged UTC on the way out.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        value = as_utc(value)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return as_utc(value)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, datetime: UtcDateTime()}


def _next_uplink_id(context: DefaultExecutionContext) -> int:
    """Primary-key value for a new ``uplinks`` row.

    The PK is (id, day) because PostgreSQL requires the partition key in it; a composite key has no
    implicit autoincrement on SQLite, so there the id is max + 1, which is race-free because every
    writing transaction on SQLite holds the database's single writer lock (BEGIN IMMEDIATE). On
    PostgreSQL it comes from the BIGSERIAL sequence.
    """
    if context.dialect.name == "postgresql":
        return int(context.connection.execute(sql_text("SELECT nextval('uplinks_id_seq')")).scalar_one())
    value = context.connection.execute(sql_text("SELECT coalesce(max(id), 0) + 1 FROM uplinks")).scalar_one()
    return int(value)


class Facility(Base):
    """A tenant: one customer site with its own local frame, badges, fences, keys and settings."""

    __tablename__ = "facilities"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    # Local-frame origin; NULL until configured or set from the first fix seen.
    origin_lat: Mapped[float | None] = mapped_column(Float)
    origin_lon: Mapped[float | None] = mapped_column(Float)
    origin_alt_m: Mapped[float] = mapped_column(Float, default=0.0)
    timezone: Mapped[str] = mapped_column(String(64), default="UTC")
    accuracy_target_m: Mapped[float] = mapped_column(Float, default=10.0)
    offline_timeout_s: Mapped[int] = mapped_column(Integer, default=900)
    # No-motion alert: seconds without a step before it is raised; 0 = off.
    no_motion_alert_s: Mapped[int] = mapped_column(Integer, default=0, server_default=sql_text("0"))
    retention_days: Mapped[int] = mapped_column(Integer, default=90)
    # Simulated uplinks (TTS console "Simulate uplink"): archived apart (status 'simulated') unless
    # the facility opts in to processing them like real ones (app.pipeline.ingest).
    process_simulated_uplinks: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sql_text("false"))
    # The cell of the facility's badges, for their battery-days estimate (fusion.energy).
    battery_capacity_mah: Mapped[float] = mapped_column(Float, default=1000.0, server_default=sql_text("1000"))
    # Downlinks the GNSS interval policy may send a badge in any 24 h (fusion.downlink_budget).
    daily_downlink_budget: Mapped[int] = mapped_column(Integer, default=10, server_default=sql_text("10"))
    created_at: Mapped[datetime]
    # Bumped by every geofence write of the facility (same transaction): the ingest reads it with
    # the badge lock and reloads its cached fences only when it changed.
    geofence_version: Mapped[int] = mapped_column(Integer, default=0, server_default=sql_text("0"))


class FacilityApplication(Base):
    """Network-server application id (TTS application_id, ChirpStack applicationId) -> facility."""

    __tablename__ = "facility_applications"

    application_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"))


class ApiKey(Base):
    """An API key; only a hash of its secret is stored. ``facility_id`` is NULL for operators."""

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    facility_id: Mapped[int | None] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"))
    role: Mapped[str] = mapped_column(String(16))  # operator | admin | manager | ingest
    name: Mapped[str] = mapped_column(String(200))
    prefix: Mapped[str] = mapped_column(String(16))  # first characters of the secret, to tell keys apart
    secret_hash: Mapped[str] = mapped_column(String(128), unique=True)  # sha256 hex of the secret
    created_at: Mapped[datetime]
    revoked_at: Mapped[datetime | None]
    last_used_at: Mapped[datetime | None]


class Badge(Base):
    __tablename__ = "badges"
    # The offline checker's one query per tick: badges not yet reported whose due time passed.
    __table_args__ = (Index("ix_badges_offline_due", "offline_alerted", "offline_due_at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    dev_eui: Mapped[str] = mapped_column(String(16), unique=True)  # lower-case hex
    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"), index=True)
    display_name: Mapped[str | None] = mapped_column(String(200))
    wearer: Mapped[str | None] = mapped_column(String(200))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    network: Mapped[str | None] = mapped_column(String(16))
    application_id: Mapped[str | None] = mapped_column(String(200))
    first_seen_at: Mapped[datetime]
    last_uplink_at: Mapped[datetime | None]  # network-server reception time of the newest uplink
    battery_pct: Mapped[int | None] = mapped_column(Integer)
    firmware: Mapped[int | None] = mapped_column(Integer)
    temperature_c: Mapped[int | None] = mapped_column(Integer)
    last_fix_at: Mapped[datetime | None]
    # Latest fused position (badge time of the newest track point).
    position_time: Mapped[datetime | None]
    position_lat: Mapped[float | None] = mapped_column(Float)
    position_lon: Mapped[float | None] = mapped_column(Float)
    position_accuracy_m: Mapped[float | None] = mapped_column(Float)
    position_heading_deg: Mapped[float | None] = mapped_column(Float)
    # Filter state after the newest (by badge time) processed uplink, and that badge time (the
    # uplink's end); with the uplink's t0, the ordering key that tells in-order from late uplinks.
    filter_state: Mapped[bytes | None] = mapped_column(LargeBinary)
    filter_time_s: Mapped[float | None] = mapped_column(Float)
    filter_t0: Mapped[int | None] = mapped_column(BigInteger)
    filter_summary: Mapped[dict[str, Any] | None]
    downlink_push_url: Mapped[str | None] = mapped_column(Text)
    downlink_api_key: Mapped[str | None] = mapped_column(Text)
    # The Things Stack over MQTT: the device's down/push topic (no X-Downlink-Push there).
    downlink_mqtt_topic: Mapped[str | None] = mapped_column(Text)
    # Alert state: when the badge is due to be reported offline (newest uplink +
    # its facility's offline_timeout_s, set by each uplink), whether that was reported, and
    # whether low battery was reported (re-armed above threshold + hysteresis).
    offline_due_at: Mapped[datetime | None]
    offline_alerted: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sql_text("false"))
    low_battery_alerted: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sql_text("false"))
    # GNSS on demand: reception time of the uplink after which the badge
    # was last asked for a fix; requests are rate-limited from it.
    fix_requested_at: Mapped[datetime | None]
    # The GNSS interval policy between uplinks (BADGETRACK_GNSS_POLICY=interval, fusion.gnss_policy).
    gnss_policy_state: Mapped[dict[str, Any] | None]
    # No-motion alert state: badge time of the newest step, and whether the
    # stillness since was reported (re-armed by the next step).
    last_step_at: Mapped[datetime | None]
    no_motion_alerted: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sql_text("false"))


class Uplink(Base):
    """The raw archive: every uplink as received, stored before (and with) its processing result.

    ``day`` (badge day of t0 when the payload decoded, else reception day) is the partition key on
    PostgreSQL; the dedup key (device + frame counter + payload) is unique within it, and a retry
    carries the same t0, hence the same day.
    """

    __tablename__ = "uplinks"
    __table_args__ = (
        UniqueConstraint("dedup_key", "day", name="uq_uplinks_dedup_day"),
        Index("ix_uplinks_badge_t0", "badge_id", "t0"),
        Index("ix_uplinks_facility_status_received", "facility_id", "status", "received_at"),
        # PostgreSQL: one partition per day, created on demand; retention drops
        # whole partitions. Ignored by SQLite.
        {"postgresql_partition_by": "RANGE (day)"},
    )

    # Always given by _next_uplink_id (the migration makes it BIGSERIAL on PostgreSQL; SQLite has
    # no autoincrement for composite keys, hence autoincrement=False here: create_all works on both).
    id: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False, default=_next_uplink_id)
    day: Mapped[date] = mapped_column(Date, primary_key=True)
    # NULL for a conflict (migration 0006): the DevEUI is a badge of another facility, named by
    # ``dev_eui`` (NULL on every other row, whose badge names it).
    badge_id: Mapped[int | None] = mapped_column(ForeignKey("badges.id", ondelete="CASCADE"))
    dev_eui: Mapped[str | None] = mapped_column(String(16))
    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"))
    network: Mapped[str] = mapped_column(String(16))
    received_at: Mapped[datetime]
    f_cnt: Mapped[int | None] = mapped_column(BigInteger)
    f_port: Mapped[int | None] = mapped_column(Integer)
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    raw: Mapped[dict[str, Any]]
    radio: Mapped[dict[str, Any] | None]
    dedup_key: Mapped[str] = mapped_column(String(64))
    # processed | decode_error | ignored (not fPort 1) | late (outside the replay window) | conflict
    # (the DevEUI is a badge of another facility: processed into nothing, for an operator to resolve)
    # | simulated (the network server's simulated uplink, archived apart: app.pipeline.ingest)
    status: Mapped[str] = mapped_column(String(16))
    error: Mapped[str | None] = mapped_column(Text)
    t0: Mapped[int | None] = mapped_column(BigInteger)  # badge time, from the payload
    t_end: Mapped[float | None] = mapped_column(Float)


class TrackChunk(Base):
    """The fused track points one processed uplink produced, as packed little-endian arrays.

    ``state_after`` is the filter checkpoint after this uplink: a late uplink rewinds to the last
    chunk ending before it and replays from there.
    """

    __tablename__ = "track_chunks"
    __table_args__ = (
        # "all badges at an instant"; "one badge, one range" is the primary key.
        Index("ix_track_chunks_t_start", "t_start"),
        {"postgresql_partition_by": "RANGE (t_start)"},
    )

    badge_id: Mapped[int] = mapped_column(ForeignKey("badges.id", ondelete="CASCADE"), primary_key=True)
    t_start: Mapped[datetime] = mapped_column(primary_key=True)  # badge time of the uplink's t0
    uplink_id: Mapped[int] = mapped_column(BigInteger, primary_key=True)
    t_end: Mapped[datetime]
    n_points: Mapped[int] = mapped_column(Integer)
    time_s: Mapped[bytes] = mapped_column(LargeBinary)  # float64 Unix seconds
    lat_deg: Mapped[bytes] = mapped_column(LargeBinary)  # float64
    lon_deg: Mapped[bytes] = mapped_column(LargeBinary)  # float64
    heading_deg: Mapped[bytes] = mapped_column(LargeBinary)  # float32
    accuracy_m: Mapped[bytes] = mapped_column(LargeBinary)  # float32, 95 % circle radius
    state_after: Mapped[bytes] = mapped_column(LargeBinary)
    events: Mapped[dict[str, Any] | None]  # gaps, fixes accepted/rejected, re-initialisations


class NetworkEventRecord(Base):
    """Non-uplink network-server events (joins, acks, status, logs), kept for inspection."""

    __tablename__ = "network_events"
    __table_args__ = (Index("ix_network_events_dev_eui_received", "dev_eui", "received_at"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    network: Mapped[str] = mapped_column(String(16))
    event: Mapped[str] = mapped_column(String(32))
    dev_eui: Mapped[str | None] = mapped_column(String(16))
    facility_id: Mapped[int | None] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"))
    received_at: Mapped[datetime]
    raw: Mapped[dict[str, Any]]


class AuditEntry(Base):
    """Who read whose location, and when (tracks, positions): personal data under LGPD/GDPR."""

    __tablename__ = "audit_log"
    __table_args__ = (Index("ix_audit_log_facility_at", "facility_id", "at"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    at: Mapped[datetime]
    key_id: Mapped[int | None] = mapped_column(Integer)
    facility_id: Mapped[int | None] = mapped_column(Integer)
    action: Mapped[str] = mapped_column(String(32))  # track | positions | ...
    badge: Mapped[str | None] = mapped_column(String(16))
    range_start: Mapped[datetime | None]
    range_end: Mapped[datetime | None]
    detail: Mapped[dict[str, Any] | None]


class Geofence(Base):
    """A zone of a facility: ``restricted`` (entering it raises an alert), ``permitted`` (leaving
    it does) or ``muster`` (an assembly point: app/evacuations). ``geometry`` is the GeoJSON
    Polygon as given (WGS84 [lon, lat] rings)."""

    __tablename__ = "geofences"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(16))  # restricted | permitted | muster
    geometry: Mapped[dict[str, Any]]
    created_at: Mapped[datetime]
    updated_at: Mapped[datetime]


class BadgeGeofenceState(Base):
    """Whether a badge was last inside a geofence (enter/exit alerts fire on changes only)."""

    __tablename__ = "badge_geofence_state"

    badge_id: Mapped[int] = mapped_column(ForeignKey("badges.id", ondelete="CASCADE"), primary_key=True)
    geofence_id: Mapped[int] = mapped_column(ForeignKey("geofences.id", ondelete="CASCADE"), primary_key=True)
    inside: Mapped[bool] = mapped_column(Boolean)
    since: Mapped[datetime]  # badge time of the track point that established ``inside``


class Alert(Base):
    """Something a facility must know about a badge: geofence_enter/exit, panic, low_battery,
    offline, ... ``time`` is when it happened (badge time), ``created_at`` when it was raised.
    The id orders alerts as raised; webhook subscriptions deliver by it (a cursor per
    subscription), so it is also the delivery order."""

    __tablename__ = "alerts"
    __table_args__ = (
        Index("ix_alerts_facility_id", "facility_id", "id"),
        Index("ix_alerts_badge_id", "badge_id", "id"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"))
    badge_id: Mapped[int] = mapped_column(ForeignKey("badges.id", ondelete="CASCADE"))
    type: Mapped[str] = mapped_column(String(32))
    geofence_id: Mapped[int | None] = mapped_column(ForeignKey("geofences.id", ondelete="SET NULL"))
    time: Mapped[datetime]
    created_at: Mapped[datetime]
    details: Mapped[dict[str, Any] | None]
    # Who took charge of it (a person in the control room), and when; NULL while nobody has.
    acknowledged_at: Mapped[datetime | None]
    acknowledged_key_id: Mapped[int | None] = mapped_column(Integer)


class Subscription(Base):
    """An outgoing alert webhook of a facility. Deliveries go in alert-id order; ``cursor`` is
    the id of the last alert delivered (or skipped as not matching ``types``)."""

    __tablename__ = "subscriptions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"), index=True)
    url: Mapped[str] = mapped_column(Text)
    secret: Mapped[str] = mapped_column(Text)
    types: Mapped[list[str] | None] = mapped_column(JSON)  # alert types delivered; null = all
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    cursor: Mapped[int] = mapped_column(BigInteger, default=0)
    failures: Mapped[int] = mapped_column(Integer, default=0)  # consecutive failed attempts
    next_attempt_at: Mapped[datetime | None]
    last_error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime]
    # Migration 0003: the delivering worker's claim (one worker per subscription at a time, no
    # transaction held during the HTTP call), and bookkeeping shown by GET /subscriptions.
    leased_until: Mapped[datetime | None]
    last_success_at: Mapped[datetime | None]
    updated_at: Mapped[datetime | None]


class Evacuation(Base):
    """One evacuation of a facility (``POST /facilities/{id}/evacuate``) until it is ended; kept
    afterwards as the record, with its board's changes (``EvacuationEvent``)."""

    __tablename__ = "evacuations"
    __table_args__ = (Index("ix_evacuations_facility_id", "facility_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"))
    started_at: Mapped[datetime]
    started_key_id: Mapped[int | None] = mapped_column(Integer)
    ended_at: Mapped[datetime | None]
    ended_key_id: Mapped[int | None] = mapped_column(Integer)
    queued: Mapped[int] = mapped_column(Integer, default=0)  # badges whose network server took the alert
    unreached: Mapped[list[str] | None] = mapped_column(JSON)  # DevEUIs that could not be told


class EvacuationEvent(Base):
    """A badge's muster status as it changed during an evacuation (the first row per badge: its
    status at the start), with the position that decided it."""

    __tablename__ = "evacuation_events"
    __table_args__ = (Index("ix_evacuation_events_evacuation_id", "evacuation_id", "id"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    evacuation_id: Mapped[int] = mapped_column(ForeignKey("evacuations.id", ondelete="CASCADE"))
    dev_eui: Mapped[str] = mapped_column(String(16))
    time: Mapped[datetime]  # when the change was seen
    status: Mapped[str] = mapped_column(String(16))  # safe | in_danger | unknown
    position_time: Mapped[datetime | None]
    lat: Mapped[float | None] = mapped_column(Float)
    lon: Mapped[float | None] = mapped_column(Float)
    accuracy_m: Mapped[float | None] = mapped_column(Float)


class FacilityBasemap(Base):
    """What the control room draws under a facility's badges: a tile server and/or a site plan
    (a PNG or JPEG, georeferenced by its south-west and north-east corners). No row: a plain
    background."""

    __tablename__ = "facility_basemaps"

    facility_id: Mapped[int] = mapped_column(ForeignKey("facilities.id", ondelete="CASCADE"), primary_key=True)
    tile_url: Mapped[str | None] = mapped_column(Text)  # XYZ template: https://tiles.example/{z}/{x}/{y}.png
    tile_attribution: Mapped[str | None] = mapped_column(Text)
    plan_image: Mapped[bytes | None] = mapped_column(LargeBinary)
    plan_content_type: Mapped[str | None] = mapped_column(String(32))
    plan_south: Mapped[float | None] = mapped_column(Float)
    plan_west: Mapped[float | None] = mapped_column(Float)
    plan_north: Mapped[float | None] = mapped_column(Float)
    plan_east: Mapped[float | None] = mapped_column(Float)
    updated_at: Mapped[datetime]
