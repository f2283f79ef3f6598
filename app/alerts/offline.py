"""The offline checker: badges whose newest uplink is older than their facility's
``offline_timeout_s`` raise one ``offline`` alert each.

Each uplink sets ``badges.offline_due_at`` (newest reception + the facility's timeout) and clears
``offline_alerted``, so a tick is ONE statement on the
``(offline_alerted, offline_due_at)`` index: ``UPDATE badges SET offline_alerted = true WHERE
NOT offline_alerted AND offline_due_at <= now RETURNING ...``, and the alerts are inserted in
the same transaction. With several ``serve`` processes the UPDATE is the claim: on PostgreSQL a
second checker waits for the first's row locks and then re-evaluates ``NOT offline_alerted``
(false by then), on SQLite writers are serialised; either way each badge is reported once per
silence. ``time`` of the alert is when it became due (last uplink + timeout); ``details`` has
the last reception and the badge's last position (where to look). Inactive badges are not
reported. A changed ``offline_timeout_s`` applies from each badge's next uplink.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from typing import cast

from sqlalchemy import Engine, Table, bindparam, false, true, update
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.records import OFFLINE, RaisedAlert, insert_alert, position_details
from app.common.periodic import PeriodicJob
from app.db.engine import writer_engine
from app.db.models import Badge, UtcDateTime

log = logging.getLogger(__name__)

_BADGES = cast(Table, Badge.__table__)
_CLAIM = (
    update(_BADGES)
    .where(_BADGES.c.offline_alerted == false(), _BADGES.c.offline_due_at <= bindparam("now", type_=UtcDateTime()),
           _BADGES.c.active == true())
    .values(offline_alerted=True)
    .returning(_BADGES.c.id, _BADGES.c.facility_id, _BADGES.c.dev_eui, _BADGES.c.offline_due_at,
               _BADGES.c.last_uplink_at, _BADGES.c.position_time, _BADGES.c.position_lat, _BADGES.c.position_lon,
               _BADGES.c.position_accuracy_m)
)


def check_offline(session_factory: sessionmaker[Session], *, now: datetime | None = None) -> list[RaisedAlert]:
    """Claim every badge that became due and insert its ``offline`` alert; one transaction."""
    now = now or datetime.now(UTC)
    engine = session_factory.kw.get("bind")
    bind = writer_engine(engine) if isinstance(engine, Engine) else None
    raised: list[RaisedAlert] = []
    with (session_factory(bind=bind) if bind is not None else session_factory()) as session, session.begin():
        connection = session.connection()
        for badge_id, facility_id, dev_eui, due, last_uplink, *position in connection.execute(_CLAIM, {"now": now}):
            raised.append(insert_alert(
                connection, facility_id=facility_id, badge_id=badge_id, dev_eui=dev_eui, type_=OFFLINE,
                time=due, created_at=now,
                details={"last_uplink_at": last_uplink.isoformat() if last_uplink is not None else None,
                         **position_details(*position)},  # where it was last seen
            ))
    if raised:
        log.info("badges offline", extra={"count": len(raised)})
    return raised


class OfflineChecker(PeriodicJob):
    """Runs :func:`check_offline` every ``interval_s`` and hands the alerts to ``on_alerts``."""

    name = "offline-checker"

    def __init__(self, session_factory: sessionmaker[Session], interval_s: float,
                 on_alerts: Callable[[Sequence[RaisedAlert]], None], *, first_delay_s: float | None = None) -> None:
        super().__init__(interval_s, first_delay_s if first_delay_s is not None else min(5.0, interval_s))
        self._session_factory = session_factory
        self._on_alerts = on_alerts

    def run_once(self) -> None:
        alerts = check_offline(self._session_factory)
        if alerts:
            self._on_alerts(alerts)
