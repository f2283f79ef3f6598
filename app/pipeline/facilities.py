"""Facilities (tenants): resolution of the facility an uplink belongs to, and its local frame.

Resolution order for a badge first seen (``resolve_facility``):
1. the network-server application id, mapped by the ``facility_applications`` table or by
   ``BADGETRACK_APPLICATIONS`` (``app-id=facility-name``; the facility is created if missing);
2. the facility of the ingest key that delivered the message (a facility-scoped ingest key);
3. the default facility (``BADGETRACK_DEFAULT_FACILITY``, origin ``BADGETRACK_ORIGIN``).

All badges of a facility share its local NED frame. Its origin is configured, or else set once
from the first GNSS fix any of its badges reports: changing it later would move every stored
filter state, so the ingest only ever sets it while still NULL, and an operator may move it only
while no badge of the facility has filter state (``move_origin``).
"""

from __future__ import annotations

import logging
from datetime import UTC, datetime
from functools import lru_cache
from typing import Any, cast

from sqlalchemy import CursorResult, Table, exists, select, update
from sqlalchemy.orm import Session

from app.db.models import Badge, Facility, FacilityApplication
from app.db.sql import insert_ignore
from app.settings import Settings
from fusion.geodesy import LocalFrame

log = logging.getLogger(__name__)


def _facility_defaults(name: str) -> dict[str, object]:
    return {
        "name": name,
        "origin_alt_m": 0.0,
        "timezone": "UTC",
        "accuracy_target_m": 10.0,
        "offline_timeout_s": 900,
        "no_motion_alert_s": 0,
        "process_simulated_uplinks": False,
        "retention_days": 90,
        "battery_capacity_mah": 1000.0,
        "daily_downlink_budget": 10,
        "created_at": datetime.now(UTC),
    }


def get_or_create_facility(session: Session, name: str, settings: Settings | None = None) -> Facility:
    """The facility called ``name``, created (race-safe) with default settings if missing."""
    facility = session.scalars(select(Facility).where(Facility.name == name)).one_or_none()
    if facility is not None:
        return facility
    values = _facility_defaults(name)
    if settings is not None:
        values["retention_days"] = settings.retention_days
    session.execute(insert_ignore(session, cast(Table, Facility.__table__), values, ["name"]))
    facility = session.scalars(select(Facility).where(Facility.name == name)).one()
    log.info("facility created", extra={"facility": name, "facility_id": facility.id})
    return facility


def ensure_default_facility(session: Session, settings: Settings) -> Facility:
    """The default facility (``settings.default_facility_name``), created if missing.

    ``settings.origin`` is applied when the facility has no origin yet; a different configured
    origin for a facility that already has one is logged and not applied (stored filter states
    and tracks are in the old frame; move it deliberately through the facilities API + reprocess).
    """
    facility = get_or_create_facility(session, settings.default_facility_name, settings)
    if settings.origin is not None:
        lat_deg, lon_deg = settings.origin
        if facility.origin_lat is None:
            set_origin(session, facility, lat_deg, lon_deg, 0.0)
        elif (facility.origin_lat, facility.origin_lon) != (lat_deg, lon_deg):
            log.warning(
                "BADGETRACK_ORIGIN differs from the default facility's stored origin; keeping the stored one",
                extra={"configured": [lat_deg, lon_deg], "stored": [facility.origin_lat, facility.origin_lon]},
            )
    return facility


def resolve_facility(
    session: Session,
    application_id: str | None,
    settings: Settings,
    *,
    key_facility_id: int | None = None,
) -> Facility:
    """The facility a badge first seen with this application id (and ingest key) belongs to."""
    if application_id:
        mapped = session.scalars(
            select(Facility)
            .join(FacilityApplication, FacilityApplication.facility_id == Facility.id)
            .where(FacilityApplication.application_id == application_id)
        ).one_or_none()
        if mapped is not None:
            return mapped
        name = settings.applications.get(application_id)
        if name is not None:
            return get_or_create_facility(session, name, settings)
    if key_facility_id is not None:
        facility = session.get(Facility, key_facility_id)
        if facility is not None:
            return facility
        log.warning("ingest key's facility no longer exists", extra={"facility_id": key_facility_id})
    return ensure_default_facility(session, settings)


@lru_cache(maxsize=1024)
def local_frame(lat_deg: float, lon_deg: float, alt_m: float) -> LocalFrame:
    """The (immutable) frame of an origin, built once per process and origin.

    Keyed by the origin values themselves, so it can never go stale: a facility whose origin
    moves simply maps to another entry.
    """
    return LocalFrame(lat_deg, lon_deg, alt_m)


def facility_frame(facility: Facility) -> LocalFrame | None:
    """The facility's local NED frame, or None while it has no origin."""
    if facility.origin_lat is None or facility.origin_lon is None:
        return None
    return local_frame(facility.origin_lat, facility.origin_lon, facility.origin_alt_m or 0.0)


def set_origin(session: Session, facility: Facility, lat_deg: float, lon_deg: float, alt_m: float) -> LocalFrame:
    """Set the origin if it is still NULL (first writer wins) and return the facility's frame.

    The conditional UPDATE is the race guard: on PostgreSQL a concurrent second writer waits on
    the row lock, then finds the origin set and updates nothing; the fresh SELECT returns the
    winner's origin.
    """
    LocalFrame(lat_deg, lon_deg, alt_m)  # validates the range before anything is written
    result = cast(CursorResult[Any], session.execute(  # an UPDATE: a cursor result with a rowcount
        update(Facility)
        .where(Facility.id == facility.id, Facility.origin_lat.is_(None))
        .values(origin_lat=lat_deg, origin_lon=lon_deg, origin_alt_m=alt_m)
        .execution_options(synchronize_session=False)
    ))
    session.refresh(facility, ["origin_lat", "origin_lon", "origin_alt_m"])
    if result.rowcount:
        log.info("facility origin set", extra={"facility_id": facility.id, "lat": lat_deg, "lon": lon_deg})
    frame = facility_frame(facility)
    assert frame is not None
    return frame


class OriginLocked(Exception):
    """The facility's origin cannot move: badges of it have filter state in its local frame."""


def move_origin(session: Session, facility: Facility, lat_deg: float | None, lon_deg: float | None) -> None:
    """Set (or clear, with None) the facility's configured origin.

    Filter states are kept in the facility's local frame: moving the origin under them would
    shift every live track, so the move is refused (:class:`OriginLocked`) once a badge of the
    facility has filter state; reprocessing is the way to re-frame stored tracks.
    """
    if (lat_deg, lon_deg) == (facility.origin_lat, facility.origin_lon):
        return
    has_state = session.scalar(
        select(exists().where(Badge.facility_id == facility.id, Badge.filter_state.is_not(None)))
    )
    if has_state:
        raise OriginLocked("the origin cannot change once badges have filter state (reprocess instead)")
    facility.origin_lat, facility.origin_lon = lat_deg, lon_deg
