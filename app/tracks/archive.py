"""The raw uplink archive as a replay reads it: a badge's stored uplinks in the canonical order
``(t0, t_end, id)``, and the checkpoint (the filter state stored after an uplink) to start from.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import date
from typing import cast

from sqlalchemy import select, tuple_
from sqlalchemy.orm import Session

from app.db.models import TrackChunk
from app.db.models import Uplink as UplinkRow
from app.tracks.chunks import to_datetime

log = logging.getLogger(__name__)

OrderKey = tuple[int, float, int]
# A row of ``_ARCHIVE_COLUMNS`` as the queries below select it: ``t0`` and ``t_end`` are nullable
# columns, but every query requires ``t0`` (processed, or ``t0 IS NOT NULL``) and the ingest stores
# ``t_end`` together with ``t0`` (both from the decoded payload), so neither is NULL here.
_ArchiveRow = tuple[int, date, int, float, bytes, str]


@dataclass(frozen=True, slots=True)
class ArchivedUplink:
    """One stored raw uplink, as the replay needs it."""

    id: int
    day: date
    t0: int
    t_end: float
    payload: bytes
    status: str

    @property
    def key(self) -> OrderKey:
        return (self.t0, self.t_end, self.id)


_ARCHIVE_COLUMNS = (UplinkRow.id, UplinkRow.day, UplinkRow.t0, UplinkRow.t_end, UplinkRow.payload, UplinkRow.status)



def find_checkpoint(
    session: Session, badge_id: int, before: OrderKey | None
) -> tuple[ArchivedUplink | None, bytes | None]:
    """The newest processed uplink ordered before ``before`` and the filter state stored after it.

    ``before=None`` means "from scratch" (no checkpoint). Returns (None, None) when there is none,
    or when its chunk is gone (then the caller replays from a fresh filter, which is still exact
    as long as the uplinks before it are gone too, as retention does).
    """
    if before is None:
        return None, None
    row = session.execute(
        select(*_ARCHIVE_COLUMNS)
        .where(
            UplinkRow.badge_id == badge_id,
            UplinkRow.status == "processed",
            UplinkRow.t0 <= before[0],
            tuple_(UplinkRow.t0, UplinkRow.t_end, UplinkRow.id) < tuple_(*before),
        )
        .order_by(UplinkRow.t0.desc(), UplinkRow.t_end.desc(), UplinkRow.id.desc())
        .limit(1)
    ).one_or_none()
    if row is None:
        return None, None
    checkpoint = ArchivedUplink(*cast(_ArchiveRow, row))
    state = session.scalars(
        select(TrackChunk.state_after)
        .where(
            TrackChunk.badge_id == badge_id,
            TrackChunk.uplink_id == checkpoint.id,
            TrackChunk.t_start >= to_datetime(checkpoint.t0),
            TrackChunk.t_start <= to_datetime(checkpoint.t_end),
        )
        .order_by(TrackChunk.t_start.desc())
        .limit(1)
    ).one_or_none()
    if not state:
        log.warning("checkpoint chunk missing, replaying from a fresh filter",
                    extra={"badge_id": badge_id, "uplink_id": checkpoint.id})
        return None, None
    return checkpoint, state


def archived_after(
    session: Session, badge_id: int, after: OrderKey | None, statuses: Sequence[str] = ("processed",),
    *, before_t0: float | None = None,
) -> list[ArchivedUplink]:
    """Stored uplinks of the badge with the given statuses ordered after ``after`` (None: all),
    in canonical order; ``before_t0``: only those with ``t0 < before_t0``."""
    query = select(*_ARCHIVE_COLUMNS).where(
        UplinkRow.badge_id == badge_id, UplinkRow.status.in_(list(statuses)), UplinkRow.t0.is_not(None)
    )
    if before_t0 is not None:
        query = query.where(UplinkRow.t0 < before_t0)
    if after is not None:
        query = query.where(
            UplinkRow.t0 >= after[0], tuple_(UplinkRow.t0, UplinkRow.t_end, UplinkRow.id) > tuple_(*after)
        )
    query = query.order_by(UplinkRow.t0, UplinkRow.t_end, UplinkRow.id)
    return [ArchivedUplink(*cast(_ArchiveRow, row)) for row in session.execute(query)]


def checkpoint_ending_by(session: Session, badge_id: int, time_s: float) -> tuple[ArchivedUplink | None, bytes | None]:
    """The newest processed uplink that ended at or before ``time_s`` and the filter state stored
    after it: where a replay from ``time_s`` on starts (smoothing a range, reprocessing since).
    (None, None) when there is none or its chunk is gone: replay from a fresh filter."""
    row = session.execute(
        select(UplinkRow.id, UplinkRow.day, UplinkRow.t0, UplinkRow.t_end, UplinkRow.payload, UplinkRow.status)
        .where(UplinkRow.badge_id == badge_id, UplinkRow.status == "processed",
               UplinkRow.t0 <= math.floor(time_s), UplinkRow.t_end <= time_s)
        .order_by(UplinkRow.t0.desc(), UplinkRow.t_end.desc(), UplinkRow.id.desc())
        .limit(1)
    ).one_or_none()
    if row is None:
        return None, None
    found = ArchivedUplink(*row)  # type: ignore[arg-type]  # processed uplinks have t0 and t_end
    # find_checkpoint(before = just after it) returns exactly it, with its stored state.
    return find_checkpoint(session, badge_id, (found.t0, found.t_end, found.id + 1))
