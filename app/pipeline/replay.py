"""Running one badge's filter over uplinks and storing what it produced: shared by the ingest's
in-order path and late-uplink replay and by reprocessing.

The stored track of a badge is, by construction, the result of processing its ``processed``
uplinks one after another in the canonical order ``(t0, t_end, id)`` from a fresh filter:
- the in-order path appends an uplink whose key is past the badge's newest (the badge row holds
  that key and the filter state after it, so it never reads history);
- a late uplink rewinds to the checkpoint stored with the newest uplink before it in that order
  (its last chunk's ``state_after``), deletes the chunks of every uplink after it, and replays
  those uplinks' stored raw payloads together with the late one.
Every step, replayed or not, restores the filter from the previous step's bytes
(``BadgeFilter.from_bytes(state)``), so both paths run the very same computation and the replayed
track equals in-order processing bit for bit.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol, cast

from sqlalchemy import Table, delete, insert, update
from sqlalchemy.orm import Session

from app.common import metrics
from app.db.models import Badge, Facility, TrackChunk
from app.db.models import Uplink as UplinkRow
from app.pipeline.facilities import facility_frame, set_origin
from app.tracks.archive import ArchivedUplink
from app.tracks.chunks import TrackArrays, chunk_rows, events_json, to_datetime
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.uplink import Uplink
from ingest.codec import DecodeError, decode_uplink

log = logging.getLogger(__name__)

@dataclass(frozen=True, slots=True)
class StepResult:
    uplink_id: int
    uplink: Uplink
    state_after: bytes
    arrays: TrackArrays
    summary: dict[str, Any]


class BadgeKey(Protocol):
    """What the runner needs of a badge: an ORM ``Badge`` or the pipeline's locked row."""

    @property
    def id(self) -> int: ...

    @property
    def facility_id(self) -> int: ...


# The chunk rows' INSERT; a group-commit batch executes it on the driver (``DriverWrites``)
# with the rows its ``BadgeRunner`` steps collected.
CHUNK_INSERT = insert(cast(Table, TrackChunk.__table__))


def delete_chunks(session: Session, badge_id: int, uplinks: Iterable[ArchivedUplink]) -> None:
    """Delete the chunk rows of these uplinks (bounded by their t0 range for index/partition use)."""
    items = list(uplinks)
    if not items:
        return
    low = min(item.t0 for item in items)
    ids = [item.id for item in items]
    for start in range(0, len(ids), 500):
        session.execute(
            delete(TrackChunk)
            .where(
                TrackChunk.badge_id == badge_id,
                TrackChunk.t_start >= to_datetime(low),
                TrackChunk.uplink_id.in_(ids[start:start + 500]),
            )
            .execution_options(synchronize_session=False)
        )


def decode_archived(session: Session, items: Sequence[ArchivedUplink]) -> tuple[list[tuple[int, Uplink]], int]:
    """Decode stored payloads again for a replay; returns the steps and how many failed.

    A stored 'processed' payload that no longer decodes (the codec became stricter) is marked
    'decode_error' with the codec's message and left out, instead of failing the whole replay.
    """
    steps: list[tuple[int, Uplink]] = []
    failed = 0
    for item in items:
        try:
            steps.append((item.id, decode_uplink(item.payload)))
        except DecodeError as error:
            failed += 1
            log.warning("stored uplink no longer decodes", extra={"uplink_id": item.id, "error": str(error)})
            session.execute(update(UplinkRow).where(UplinkRow.id == item.id, UplinkRow.day == item.day)
                            .values(status="decode_error", error=str(error)))
    return steps, failed


class BadgeRunner:
    """Runs one badge's filter step by step in one transaction, writing a chunk per uplink.

    ``frame`` (the facility's frame, if the caller read it already, e.g. with the badge lock)
    spares loading the facility; the ``Facility`` row is then only loaded when a fix must set a
    still-missing origin. Chunks are written with Core on the session's connection (no ORM
    bulk-insert machinery: this is the hot path of every uplink), or, given ``chunk_sink``,
    appended to it for the caller to insert with the rest of its batch (group commit). Given
    ``fix_sink``, each step's fix counts (used, rejected, re-initialised) are appended to it for the
    caller to record once its transaction has committed, instead of being recorded at once.
    """

    def __init__(
        self,
        session: Session,
        badge: BadgeKey,
        facility: Facility | None,
        config: FilterConfig | None,
        *,
        frame: LocalFrame | None = None,
        chunk_sink: list[dict[str, Any]] | None = None,
        fix_sink: list[tuple[int, int, int]] | None = None,
    ) -> None:
        self._session = session
        self._chunk_sink = chunk_sink
        self._fix_sink = fix_sink
        self._badge_id = badge.id
        self._facility_id = badge.facility_id
        self._facility = facility
        self._config = config
        self._frame: LocalFrame | None = frame if frame is not None else (
            facility_frame(facility) if facility is not None else None)

    @property
    def frame(self) -> LocalFrame | None:
        return self._frame

    def _frame_for(self, uplink: Uplink) -> LocalFrame | None:
        if self._frame is None and uplink.fix is not None:
            # The facility's first fix ever sets its origin (FUSION.md: facility-wide origin).
            facility = self._facility or self._session.get(Facility, self._facility_id)
            assert facility is not None  # foreign key
            self._facility = facility
            self._frame = set_origin(self._session, facility, uplink.fix.lat, uplink.fix.lon, float(uplink.fix.alt_m))
        return self._frame

    def step(self, state: bytes | None, uplink_id: int, uplink: Uplink) -> StepResult:
        """Process ``uplink`` from checkpoint ``state`` (None: fresh filter) and store its chunk."""
        filt = BadgeFilter.from_bytes(state, self._config) if state else BadgeFilter(self._config)
        frame = self._frame_for(uplink)
        output = filt.process(uplink, frame)
        counts = (sum(fix.accepted for fix in output.fixes),
                  sum(not fix.accepted and not fix.reinitialised for fix in output.fixes),
                  sum(fix.reinitialised for fix in output.fixes))
        if self._fix_sink is not None:
            self._fix_sink.append(counts)
        else:
            metrics.record_fixes(used=counts[0], rejected=counts[1], reinitialised=counts[2])
        state_after = filt.to_bytes()
        arrays = TrackArrays.from_points(output.points, frame)
        rows = chunk_rows(
            badge_id=self._badge_id,
            uplink_id=uplink_id,
            t0_s=float(uplink.t0),
            end_s=uplink.end_s,
            arrays=arrays,
            state_after=state_after,
            events=events_json(output, uplink),
        )
        if self._chunk_sink is not None:
            self._chunk_sink.extend(rows)
        else:  # one row (the usual case) as a single execute; several as one executemany
            self._session.connection().execute(CHUNK_INSERT, rows[0] if len(rows) == 1 else rows)
        return StepResult(uplink_id, uplink, state_after, arrays, filt.summary())

    def run(self, state: bytes | None, steps: Sequence[tuple[int, Uplink]]) -> list[StepResult]:
        results: list[StepResult] = []
        for uplink_id, uplink in steps:
            result = self.step(state, uplink_id, uplink)
            state = result.state_after
            results.append(result)
        return results


def newest_point(results: Sequence[StepResult]) -> TrackArrays | None:
    """The newest track point of a (re)computed chain, as a one-point ``TrackArrays``.

    It is the last point of the last step that produced any (steps before a badge's first fix
    produce none); None when no step did. This is what the badge row stores as its position and
    what a replay publishes on the live stream, so both use this one definition.
    """
    for result in reversed(results):
        if len(result.arrays):
            return result.arrays.take(slice(-1, None))
    return None


def position_values(point: TrackArrays) -> dict[str, Any]:
    """The badge's ``position_*`` columns for a one-point ``TrackArrays``, exactly as stored
    (so that a value read back from the row compares equal to one computed here)."""
    return {
        "position_time": to_datetime(float(point.time_s[-1])),
        "position_lat": float(point.lat_deg[-1]),
        "position_lon": float(point.lon_deg[-1]),
        "position_accuracy_m": float(point.accuracy_m[-1]),
        "position_heading_deg": float(point.heading_deg[-1]),
    }


def chain_end_values(
    last_fix_at: datetime | None, results: Sequence[StepResult], *, newest_status: bool
) -> dict[str, Any]:
    """The badge columns to set after the last steps of its (re)computed chain.

    ``results`` end with the newest uplink of the badge in canonical order. ``newest_status``:
    apply that uplink's status block (battery, firmware, temperature); False when the newest
    uplink is not the one just received (a late uplink's status is stale). ``last_fix_at`` is the
    badge's current value (only ever moved forward).
    """
    if not results:
        return {}
    last = results[-1]
    values: dict[str, Any] = {
        "filter_state": last.state_after,
        "filter_time_s": last.uplink.end_s,
        "filter_t0": last.uplink.t0,
        "filter_summary": last.summary,
    }
    newest = newest_point(results)
    if newest is not None:
        values.update(position_values(newest))
    fix_times = [r.uplink.fix_time_s for r in results if r.uplink.fix_time_s is not None]
    if fix_times:
        newest_fix = to_datetime(max(fix_times))
        if last_fix_at is None or newest_fix > last_fix_at:
            values["last_fix_at"] = newest_fix
    status = last.uplink.status
    if newest_status and status is not None:
        if status.battery_pct is not None:
            values["battery_pct"] = status.battery_pct
        values["firmware"] = status.firmware
        values["temperature_c"] = status.temperature_c
    return values


def apply_chain_end(badge: Badge, results: Sequence[StepResult], *, newest_status: bool) -> None:
    """``chain_end_values`` applied to an ORM ``Badge``."""
    for name, value in chain_end_values(badge.last_fix_at, results, newest_status=newest_status).items():
        setattr(badge, name, value)
