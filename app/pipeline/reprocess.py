"""Recompute stored tracks from the raw archive (``badgetrack reprocess [--badge X] [--since T]``).

After a tuning change (``fusion.config``) or a fix in the filter, the stored chunks no longer
match what the filter would compute. For each badge, in its own transaction (the badge row is
locked, so live ingestion of that badge waits and other badges go on), this rewinds to the
checkpoint of the newest processed uplink that ended at or before ``since`` (or starts from a
fresh filter), deletes the chunks after it and replays every stored ``processed`` and ``late``
uplink after it in canonical order: uplinks that were archived as too late for the live replay
window are put in their place now and become ``processed``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.common.time import as_utc
from app.db.engine import writer_engine
from app.db.models import Badge, Facility, TrackChunk
from app.db.models import Uplink as UplinkRow
from app.pipeline.replay import (
    BadgeRunner,
    apply_chain_end,
    decode_archived,
    delete_chunks,
)
from app.tracks.archive import archived_after, checkpoint_ending_by
from fusion.config import FilterConfig

log = logging.getLogger(__name__)


class UnknownBadgeError(LookupError):
    """``--badge`` names no stored badge."""


@dataclass
class ReprocessReport:
    badges: int = 0
    uplinks: int = 0  # replayed into the track
    late_included: int = 0  # formerly 'late', now in the track
    decode_errors: int = 0  # stored as processed but no longer decoding (marked decode_error)
    duration_s: float = 0.0
    badge_eui: list[str] = field(default_factory=list)


def reprocess(
    session_factory: sessionmaker[Session],
    *,
    badge: str | None = None,
    since: datetime | None = None,
    progress: Callable[[int, int], None] | None = None,
    config: FilterConfig | None = None,
) -> ReprocessReport:
    """Recompute the tracks of one badge (dev_eui) or all, from ``since`` (None: from scratch)."""
    started = time.perf_counter()
    engine = writer_engine(session_factory.kw["bind"])
    with session_factory() as session:
        query = select(Badge.id, Badge.dev_eui).order_by(Badge.id)
        if badge is not None:
            query = query.where(Badge.dev_eui == badge.strip().lower())
        targets = list(session.execute(query).all())
    if badge is not None and not targets:
        raise UnknownBadgeError(f"no badge with dev_eui {badge!r}")
    report = ReprocessReport()
    if progress is not None:
        progress(0, len(targets))
    since_s = None if since is None else as_utc(since).timestamp()
    for done, (badge_id, dev_eui) in enumerate(targets, start=1):
        with session_factory(bind=engine) as session, session.begin():
            _reprocess_badge(session, badge_id, since_s, config, report)
        report.badges += 1
        report.badge_eui.append(dev_eui)
        if progress is not None:
            progress(done, len(targets))
    report.duration_s = time.perf_counter() - started
    log.info("reprocess done", extra={"badges": report.badges, "uplinks": report.uplinks,
                                      "late_included": report.late_included, "duration_s": report.duration_s})
    return report


def _reprocess_badge(
    session: Session, badge_id: int, since_s: float | None, config: FilterConfig | None, report: ReprocessReport
) -> None:
    badge = session.scalars(select(Badge).where(Badge.id == badge_id).with_for_update()).one()
    facility = session.get(Facility, badge.facility_id)
    assert facility is not None  # foreign key
    checkpoint, state = (None, None) if since_s is None else checkpoint_ending_by(session, badge_id, since_s)
    replay = archived_after(session, badge_id, checkpoint.key if checkpoint else None, ("processed", "late"))
    if checkpoint is None:
        session.execute(delete(TrackChunk).where(TrackChunk.badge_id == badge_id)
                        .execution_options(synchronize_session=False))
    else:
        delete_chunks(session, badge_id, replay)
    steps, failed = decode_archived(session, replay)
    report.decode_errors += failed
    decoded_ids = {uplink_id for uplink_id, _uplink in steps}
    for item in replay:
        if item.status == "late" and item.id in decoded_ids:
            report.late_included += 1
            session.execute(update(UplinkRow).where(UplinkRow.id == item.id, UplinkRow.day == item.day)
                            .values(status="processed"))
    results = BadgeRunner(session, badge, facility, config).run(state, steps)
    report.uplinks += len(results)
    if results:
        apply_chain_end(badge, results, newest_status=True)
    elif checkpoint is None:
        badge.filter_state = badge.filter_time_s = badge.filter_t0 = badge.filter_summary = None
    else:
        badge.filter_state, badge.filter_time_s, badge.filter_t0 = state, checkpoint.t_end, checkpoint.t0
