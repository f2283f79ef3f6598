"""The delivery horizon: the highest alert id below which no alert can still appear.

Alert ids come from a sequence when the INSERT runs, but transactions commit in their own order:
on PostgreSQL, ingest transaction A may take id 10, B id 11, and B commit first. A worker that
delivered 11 and moved its cursor to 11 would never deliver 10. So workers deliver only up to
the horizon: the end of the run of consecutive ids seen so far. A missing id (a gap) is either
a transaction still open (it will appear within milliseconds, ingest transactions are short) or
one that rolled back (it never will); the horizon waits ``grace_s`` for it, then passes it. A
gap whose following alert is already much older than the grace (found after a restart) is
passed at once. On SQLite writes are serialised and a rolled-back id is reused, so gaps only
come from deleted alerts.

Ids are global (every facility shares the sequence), so the horizon is global too.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import UTC, datetime, timedelta

from sqlalchemy.orm import Session

from app.notify.webhooks import store

SCAN_LIMIT = 5000
# A gap followed by an alert created this long ago is settled already (clock skew margin
# between serve processes included).
_OLD_S = 60.0


class Horizon:
    def __init__(self, grace_s: float, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.grace_s = grace_s
        self._clock = clock
        self.value: int | None = None
        self._gap_seen_at: dict[int, float] = {}  # id after the gap -> when it was first seen

    def advance(self, session: Session) -> int:
        """Scan ids above the current horizon and move it as far as consecutive (or settled) ids go."""
        if self.value is None:
            lowest = store.lowest_active_cursor(session)
            self.value = int(lowest) if lowest is not None else store.current_max_alert_id(session)
        now = self._clock()
        wall = datetime.now(UTC)
        horizon = self.value
        for alert_id, created_at in store.ids_after(session, horizon, SCAN_LIMIT):
            if alert_id != horizon + 1:
                first_seen = self._gap_seen_at.setdefault(alert_id, now)
                old = created_at is not None and created_at < wall - timedelta(seconds=self.grace_s + _OLD_S)
                if not old and now - first_seen < self.grace_s:
                    break
                self._gap_seen_at.pop(alert_id, None)
            horizon = alert_id
        self.value = horizon
        for gap_id in [gap_id for gap_id in self._gap_seen_at if gap_id <= horizon]:
            del self._gap_seen_at[gap_id]
        return horizon
