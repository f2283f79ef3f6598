"""Privacy retention: raw uplinks, track chunks, network events and alerts older than each facility's
``retention_days`` are deleted by a periodic background job.

Deletion is batched (``batch_rows`` rows per transaction, one DELETE statement each) so that the
ingest writer never waits behind one long transaction; on SQLite each batch is a short write
lock, on PostgreSQL a short set of row locks. On PostgreSQL, day partitions of ``uplinks`` and
``track_chunks`` that lie wholly before every facility's cutoff are dropped instead of deleted
row by row.

What counts as "older": an uplink by its reception time (``received_at``), a track chunk by the
badge time of its last point (``t_end``), a network event by ``received_at``, an alert by when it
was raised (``created_at``: server time, like reception, so a badge's wrong clock cannot keep or
drop it). A badge's latest
position is cleared when it is older than the cutoff too (it is a track point like any other).
The audit log is kept: it is the record of who accessed the data, not the data itself.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import Delete, Engine, and_, delete, select, tuple_, update
from sqlalchemy.orm import Session, sessionmaker

from app.common.periodic import PeriodicJob
from app.db.models import Alert, Badge, Facility, NetworkEventRecord, TrackChunk, Uplink
from app.settings import Settings

log = logging.getLogger(__name__)

DEFAULT_BATCH_ROWS = 5000


@dataclass
class PurgeReport:
    uplinks: int = 0
    track_chunks: int = 0
    network_events: int = 0
    alerts: int = 0
    positions_cleared: int = 0
    partitions_dropped: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.uplinks + self.track_chunks + self.network_events + self.alerts


def _batched(
    session_factory: sessionmaker[Session], statement_for_batch: Callable[[int], Delete], batch_rows: int
) -> int:
    """Run ``statement_for_batch(batch_rows)`` in its own transaction until it deletes nothing."""
    deleted = 0
    while True:
        with session_factory() as session:
            result = session.execute(statement_for_batch(batch_rows))
            session.commit()
        count = int(getattr(result, "rowcount", 0) or 0)  # DML results are CursorResults
        deleted += count
        if count < batch_rows:
            return deleted


def _purge_facility(
    session_factory: sessionmaker[Session], facility_id: int, cutoff: datetime, batch_rows: int, report: PurgeReport
) -> None:
    def by_id(model: Any, time_column: Any) -> Callable[[int], Delete]:
        """Batches of a facility's rows of ``model`` (an ``id`` key) whose time is before the cutoff."""

        def batch(limit: int) -> Delete:
            ids = (
                select(model.id).where(model.facility_id == facility_id, time_column < cutoff)
                .limit(limit).scalar_subquery()
            )
            return delete(model).where(model.id.in_(ids)).execution_options(synchronize_session=False)

        return batch

    badge_ids = select(Badge.id).where(Badge.facility_id == facility_id).scalar_subquery()

    def chunks_batch(limit: int) -> Delete:
        # t_start <= t_end, so the t_start bound lets the primary key (badge_id, t_start, ...) range-scan.
        keys = (
            select(TrackChunk.badge_id, TrackChunk.t_start, TrackChunk.uplink_id)
            .where(TrackChunk.badge_id.in_(badge_ids), TrackChunk.t_start < cutoff, TrackChunk.t_end < cutoff)
            .limit(limit)
        )
        return (
            delete(TrackChunk)
            .where(tuple_(TrackChunk.badge_id, TrackChunk.t_start, TrackChunk.uplink_id).in_(keys))
            .execution_options(synchronize_session=False)
        )

    report.alerts += _batched(session_factory, by_id(Alert, Alert.created_at), batch_rows)
    report.uplinks += _batched(session_factory, by_id(Uplink, Uplink.received_at), batch_rows)
    report.track_chunks += _batched(session_factory, chunks_batch, batch_rows)
    report.network_events += _batched(
        session_factory, by_id(NetworkEventRecord, NetworkEventRecord.received_at), batch_rows
    )
    with session_factory() as session:
        result = session.execute(
            update(Badge)
            .where(and_(Badge.facility_id == facility_id, Badge.position_time < cutoff))
            .values(position_time=None, position_lat=None, position_lon=None,
                    position_accuracy_m=None, position_heading_deg=None)
            .execution_options(synchronize_session=False)
        )
        session.commit()
        report.positions_cleared += int(getattr(result, "rowcount", 0) or 0)


def _drop_partitions(session_factory: sessionmaker[Session], before: datetime, report: PurgeReport) -> None:
    """Drop PostgreSQL day partitions wholly before ``before`` (the oldest cutoff of all facilities).

    A no-op on SQLite.
    """
    from app.db.partitions import drop_partitions_before

    with session_factory() as session:
        engine = session.get_bind()
    assert isinstance(engine, Engine)
    report.partitions_dropped.extend(drop_partitions_before(engine, before.date()))


def purge_expired(
    session_factory: sessionmaker[Session],
    settings: Settings,
    *,
    now: datetime | None = None,
    batch_rows: int = DEFAULT_BATCH_ROWS,
) -> PurgeReport:
    """Delete everything past retention, facility by facility; returns what was removed."""
    now = now or datetime.now(UTC)
    report = PurgeReport()
    with session_factory() as session:
        facilities = [(fid, days) for fid, days in session.execute(select(Facility.id, Facility.retention_days))]
    if not facilities:
        return report
    cutoffs = {}
    for facility_id, days in facilities:
        retention_days = days if days and days > 0 else settings.retention_days
        cutoffs[facility_id] = now - timedelta(days=retention_days)
    # Partitions first: whole days before every facility's cutoff go at once.
    _drop_partitions(session_factory, min(cutoffs.values()), report)
    for facility_id, cutoff in cutoffs.items():
        _purge_facility(session_factory, facility_id, cutoff, batch_rows, report)
    if report.total or report.partitions_dropped or report.positions_cleared:
        log.info(
            "retention purge: %d uplinks, %d track chunks, %d network events, %d alerts, %d positions, partitions %s",
            report.uplinks, report.track_chunks, report.network_events, report.alerts, report.positions_cleared,
            report.partitions_dropped,
        )
    return report


class RetentionJob(PeriodicJob):
    """Runs :func:`purge_expired` every ``interval_s`` (default ``retention_interval_s``)."""

    name = "retention"

    def __init__(
        self, session_factory: sessionmaker[Session], settings: Settings, *,
        interval_s: float | None = None, first_delay_s: float | None = None,
    ) -> None:
        super().__init__(interval_s if interval_s is not None else settings.retention_interval_s, first_delay_s)
        self._session_factory = session_factory
        self._settings = settings
        self.last_report: PurgeReport | None = None

    def run_once(self) -> None:
        self.last_report = purge_expired(self._session_factory, self._settings)
