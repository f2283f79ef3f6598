"""The muster watch of ``badgetrack serve``: every ``interval_s`` it recomputes the board of each
running evacuation, records its status changes and, when anything on the board moved, streams it
as a ``{"type": "muster", ...}`` live message to the facility's clients.

A periodic job rather than a hook in the ingest: the board also changes with no uplink at all
(a badge falls silent past its offline timeout), and the ingest path stays free of evacuation
logic. Every serving process runs one; the record's changes are computed against the stored
events, so a second process finds nothing left to record.
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import Engine

from app.common.periodic import PeriodicJob
from app.db.engine import make_session_factory, writer_engine
from app.evacuations import store
from app.notify.live import MUSTER, LiveHub, LiveMessage


class MusterWatch(PeriodicJob):
    name = "muster-watch"

    def __init__(self, engine: Engine, live: LiveHub, interval_s: float) -> None:
        super().__init__(interval_s, first_delay_s=min(1.0, interval_s))
        self._readers = make_session_factory(engine)
        # Read the boards, then record: SQLite's writer lock taken at BEGIN (app.db.engine).
        self._writers = make_session_factory(writer_engine(engine))
        self._live = live
        self._published: dict[int, tuple[tuple[str, str, str | None], ...]] = {}  # evacuation -> board key

    def run_once(self) -> None:
        with self._readers() as session:
            if not store.active(session, None) and not self._published:
                return  # the usual case: no evacuation, no writer lock taken
        now = datetime.now(UTC)
        with self._writers() as session:
            boards = [store.live_board(session, evacuation, now) for evacuation in store.active(session, None)]
            for board in boards:
                store.record_changes(session, board)
            session.commit()
        running = set()
        for board in boards:
            running.add(board.evacuation.id)
            body = board.as_json()
            key = tuple((entry["badge"], entry["status"], entry["time"]) for entry in body["badges"])
            if self._published.get(board.evacuation.id) != key:
                self._published[board.evacuation.id] = key
                self._live.publish(LiveMessage.make(MUSTER, board.evacuation.facility_id, None, body))
        for ended in set(self._published) - running:
            del self._published[ended]
