"""The access audit log: who (API key) read whose location (badge, range), and when; also the
live streams opened and the downlinks sent to badges.

A location is returned by more than tracks and positions: badges carry their newest position,
alerts carry the position they were raised at (``details``), raw uplinks carry payloads that
hold GNSS fixes. Every answer that returns one is audited, writes that answer the object
included (``PUT /badges``, ``POST /alerts/{id}/ack``).

Worker locations are personal data (LGPD, GDPR); every read of a track or of positions, and
every live stream, is recorded *before* the data is sent, in its own committed transaction, so
that a read whose response is interrupted is still on record. A downlink is recorded once the
network server has accepted it (a refused one changed nothing on the badge).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable
from datetime import UTC, datetime
from typing import Any, Literal

from sqlalchemy.orm import Session, sessionmaker

from app.access.auth import Principal
from app.db.models import AuditEntry

log = logging.getLogger(__name__)

#: What is audited: reads of tracks, of positions, of badges (which carry their latest
#: position), of alerts (their position at raising), of raw uplinks (payloads with fixes), opened
#: live streams, downlinks sent, evacuation boards and records read or ended.
AuditAction = Literal["track", "positions", "badges", "alerts", "uplinks", "live", "downlink", "evacuation"]


def record_access(
    session_factory: sessionmaker[Session],
    principal: Principal,
    *,
    action: AuditAction,
    facility_id: int | None,
    badge: str | None = None,
    range_start: datetime | None = None,
    range_end: datetime | None = None,
    detail: dict[str, Any] | None = None,
) -> int:
    """Write one audit entry and commit; returns its id. ``facility_id`` is the data's facility."""
    entry = AuditEntry(
        at=datetime.now(UTC),
        key_id=principal.key_id,
        facility_id=facility_id,
        action=action,
        badge=badge,
        range_start=range_start,
        range_end=range_end,
        detail=detail,
    )
    with session_factory() as session:
        session.add(entry)
        session.commit()
        entry_id = int(entry.id)
    log.info(
        "audit",
        extra={"audit_id": entry_id, "action": action, "key_id": principal.key_id, "role": principal.role,
               "badge": badge, "facility_id": facility_id},
    )
    return entry_id


def record_access_per_facility(
    session_factory: sessionmaker[Session],
    principal: Principal,
    *,
    action: AuditAction,
    facility_ids: Iterable[int | None],
    scope: int | None,
    detail: dict[str, Any] | None = None,
    range_start: datetime | None = None,
    range_end: datetime | None = None,
    counted: str = "badges",
) -> None:
    """One entry per facility whose objects a read returned (``detail[counted]``: how many
    badges, alerts, uplinks), so that each facility's admins see the reads of their workers; a
    read that found nothing is one entry for the ``scope`` it asked about."""
    counts = Counter(facility_ids) or Counter({scope: 0})
    for facility_id, count in counts.items():
        record_access(
            session_factory, principal, action=action, facility_id=facility_id,
            range_start=range_start, range_end=range_end, detail={**(detail or {}), counted: count},
        )
