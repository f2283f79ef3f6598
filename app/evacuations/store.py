"""Evacuations in the database: start one, read its board, record its changes, end it.

A running evacuation's board is computed from the badge rows (each badge's latest fused
position and reception time: one query) and the facility's muster zones, so that the API, the
live stream and the record agree. Each change of a badge's status is kept as an
``EvacuationEvent`` (its first row: the status when first seen); an ended evacuation's board is
the last event of each badge, frozen at the end.
"""

from __future__ import annotations

import csv
import io
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.alerts.geometry import GeometryError, Polygon, parse_polygon
from app.db.models import Badge, Evacuation, EvacuationEvent, Facility, Geofence
from app.evacuations.muster import BadgeState, MusterEntry, board, counts, in_board_order

log = logging.getLogger(__name__)

MUSTER = "muster"  # the geofence kind of assembly points


@dataclass(frozen=True)
class Board:
    evacuation: Evacuation
    at: datetime  # the board's instant: now, or the end
    entries: list[MusterEntry]

    def as_json(self) -> dict[str, Any]:
        """The body of ``GET /evacuations/{id}`` and of a ``muster`` live message."""
        evacuation = self.evacuation
        return {
            "id": evacuation.id,
            "facility_id": evacuation.facility_id,
            "started_at": _iso(evacuation.started_at),
            "ended_at": _iso(evacuation.ended_at),
            "elapsed_s": round((self.at - evacuation.started_at).total_seconds(), 1),
            "queued": evacuation.queued,
            "unreached": list(evacuation.unreached or []),
            "counts": counts(self.entries),
            "badges": [
                {"badge": e.badge, "name": e.name, "status": e.status, "time": _iso(e.time), "lat": e.lat,
                 "lon": e.lon, "accuracy_m": e.accuracy_m, "age_s": None if e.age_s is None else round(e.age_s, 1)}
                for e in self.entries
            ],
            "updated_at": _iso(self.at),
        }

    def statuses(self) -> dict[str, str]:
        return {entry.badge: entry.status for entry in self.entries}


def _iso(moment: datetime | None) -> str | None:
    return None if moment is None else moment.isoformat().replace("+00:00", "Z")


def begin(session: Session, facility_id: int, *, key_id: int | None, queued: int, unreached: Sequence[str],
          now: datetime) -> Evacuation:
    """A new evacuation of the facility, or the one already running (one board per facility: a
    second press of the button re-alerts the wearers but does not restart the count)."""
    running = active(session, facility_id)
    if running:
        return running[0]
    evacuation = Evacuation(facility_id=facility_id, started_at=now, started_key_id=key_id, queued=queued,
                            unreached=list(unreached))
    session.add(evacuation)
    session.flush()
    record_changes(session, live_board(session, evacuation, now))  # the record starts with everyone's status
    return evacuation


def active(session: Session, facility_id: int | None) -> list[Evacuation]:
    """Running evacuations, newest first (``facility_id`` None: of every facility)."""
    query = select(Evacuation).where(Evacuation.ended_at.is_(None))
    if facility_id is not None:
        query = query.where(Evacuation.facility_id == facility_id)
    return list(session.scalars(query.order_by(Evacuation.id.desc())))


def muster_zones(session: Session, facility_id: int) -> list[Polygon]:
    zones = []
    for fence_id, geometry in session.execute(
            select(Geofence.id, Geofence.geometry).where(Geofence.facility_id == facility_id, Geofence.kind == MUSTER)):
        try:
            zones.append(parse_polygon(geometry))
        except GeometryError as exc:  # validated on write; only a hand-edited row gets here
            log.error("stored muster zone is invalid; ignored", extra={"geofence_id": fence_id, "error": str(exc)})
    return zones


def live_board(session: Session, evacuation: Evacuation, now: datetime) -> Board:
    """The board of a running evacuation at ``now``: every active badge of the facility."""
    facility = session.get(Facility, evacuation.facility_id)
    offline_timeout_s = float(facility.offline_timeout_s if facility else 900)
    rows = session.execute(
        select(Badge.dev_eui, Badge.display_name, Badge.last_uplink_at, Badge.position_time, Badge.position_lat,
               Badge.position_lon, Badge.position_accuracy_m)
        .where(Badge.facility_id == evacuation.facility_id, Badge.active.is_(True))
    ).all()
    states = [BadgeState(dev_eui, name or dev_eui, heard, time, lat, lon, accuracy)
              for dev_eui, name, heard, time, lat, lon, accuracy in rows]
    entries = board(states, started_at=evacuation.started_at, now=now, offline_timeout_s=offline_timeout_s,
                    muster_zones=muster_zones(session, evacuation.facility_id))
    return Board(evacuation, now, entries)


def recorded_board(session: Session, evacuation: Evacuation) -> Board:
    """The board of an ended evacuation: each badge's last recorded status, at the end."""
    ended_at = evacuation.ended_at
    assert ended_at is not None
    names = _names(session, evacuation.facility_id)
    entries = [
        MusterEntry(badge=event.dev_eui, name=names.get(event.dev_eui, event.dev_eui), status=event.status,
                    time=event.position_time, lat=event.lat, lon=event.lon, accuracy_m=event.accuracy_m,
                    age_s=None if event.position_time is None else (ended_at - event.position_time).total_seconds())
        for event in _last_events(session, evacuation.id)
    ]
    return Board(evacuation, ended_at, in_board_order(entries))


def board_of(session: Session, evacuation: Evacuation, now: datetime) -> Board:
    if evacuation.ended_at is not None:
        return recorded_board(session, evacuation)
    return live_board(session, evacuation, now)


def _last_events(session: Session, evacuation_id: int) -> list[EvacuationEvent]:
    newest = (select(func.max(EvacuationEvent.id)).where(EvacuationEvent.evacuation_id == evacuation_id)
              .group_by(EvacuationEvent.dev_eui).scalar_subquery())
    return list(session.scalars(select(EvacuationEvent).where(EvacuationEvent.id.in_(newest))
                                .order_by(EvacuationEvent.dev_eui)))


def _unrecorded(session: Session, current: Board) -> list[EvacuationEvent]:
    """The events ``current`` adds to the record: every badge whose status differs from its last one."""
    last = {event.dev_eui: event.status for event in _last_events(session, current.evacuation.id)}
    return [EvacuationEvent(evacuation_id=current.evacuation.id, dev_eui=entry.badge, time=current.at,
                            status=entry.status, position_time=entry.time, lat=entry.lat, lon=entry.lon,
                            accuracy_m=entry.accuracy_m)
            for entry in current.entries if last.get(entry.badge) != entry.status]


def record_changes(session: Session, current: Board) -> int:
    """Add the changes of ``current`` to the record; how many."""
    changed = _unrecorded(session, current)
    session.add_all(changed)
    return len(changed)


def end(session: Session, evacuation: Evacuation, *, key_id: int | None, now: datetime) -> Board:
    """Record the last changes and close the evacuation; its frozen board."""
    record_changes(session, live_board(session, evacuation, now))
    evacuation.ended_at = now
    evacuation.ended_key_id = key_id
    session.flush()
    return recorded_board(session, evacuation)


CSV_COLUMNS = ("evacuation", "time", "badge", "name", "status", "position_time", "lat", "lon", "accuracy_m")


def record_csv(session: Session, evacuation: Evacuation, now: datetime) -> str:
    """The whole record: every status change of every badge, in the order seen; for a running
    evacuation up to ``now`` (the changes the watch has not stored yet included, not stored)."""
    names = _names(session, evacuation.facility_id)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    events = list(session.scalars(select(EvacuationEvent).where(EvacuationEvent.evacuation_id == evacuation.id)
                                  .order_by(EvacuationEvent.id)))
    if evacuation.ended_at is None:
        events += _unrecorded(session, live_board(session, evacuation, now))
    for event in events:
        writer.writerow([evacuation.id, _iso(event.time), event.dev_eui, names.get(event.dev_eui, event.dev_eui),
                         event.status, _iso(event.position_time) or "", _blank(event.lat), _blank(event.lon),
                         _blank(event.accuracy_m)])
    return out.getvalue()


def _names(session: Session, facility_id: int) -> dict[str, str]:
    rows = session.execute(select(Badge.dev_eui, Badge.display_name).where(Badge.facility_id == facility_id))
    return {dev_eui: name or dev_eui for dev_eui, name in rows}


def _blank(value: float | None) -> str:
    return "" if value is None else repr(value)
