"""The raw archive as a portable backup: NDJSON out of one database, into another.

Tracks, alerts and badge state are all derived from the raw uplinks (``badgetrack reprocess``
rebuilds them), so the archive plus what the filter needs to reproduce the tracks (each
facility's local-frame origin and settings, each badge's facility) is a complete, engine-neutral
backup: SQLite to PostgreSQL and back. One JSON object per line, in this order:

- ``{"kind": "facility", "name": ..., "origin_lat": ..., ...}``: the facilities of the badges;
- ``{"kind": "badge", "dev_eui": ..., "facility": <name>, ...}``;
- ``{"kind": "uplink", "dev_eui": ..., "facility": <name>, "in_badge": true, "received_at": ...,
  "payload": <base64>, "raw": {...}, ...}`` in reception order (the order the pipeline saw them);
  ``in_badge`` false for a device conflict, archived outside any badge.

Export streams (server-side cursor, ``yield_per``); import commits in batches, inserting uplinks
with ``ON CONFLICT DO NOTHING`` on their dedup key, so an import repeated or resumed after an
interruption stores each uplink once. Imported facilities and badges that exist already (by name,
by DevEUI) are kept as they are.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from datetime import UTC, date, datetime
from typing import Any, TextIO, cast

from sqlalchemy import Engine, Table, func, select
from sqlalchemy.orm import Session

from app.db import partitions
from app.db.engine import writer_engine
from app.db.models import Badge, Facility
from app.db.models import Uplink as UplinkRow
from app.db.sql import insert_ignore, next_uplink_id

Progress = Callable[[int, int | None], None]

_FACILITY_FIELDS = ("name", "origin_lat", "origin_lon", "origin_alt_m", "timezone", "accuracy_target_m",
                    "offline_timeout_s", "no_motion_alert_s", "retention_days")
_BADGE_FIELDS = ("dev_eui", "display_name", "wearer", "active", "network", "application_id")
_UPLINK_FIELDS = ("network", "f_cnt", "f_port", "raw", "radio", "dedup_key", "status", "error", "t0", "t_end")
_BATCH = 500


class ArchiveFormatError(ValueError):
    """A line that is not an archive record (with its line number)."""


@dataclass(frozen=True)
class ArchiveRange:
    facility: str | None = None  # name; None: every facility
    since: datetime | None = None  # reception time, inclusive
    until: datetime | None = None  # reception time, exclusive


@dataclass
class ImportReport:
    facilities: int = 0  # created
    badges: int = 0  # created
    uplinks: int = 0  # stored
    duplicates: int = 0  # already there


def _uplink_filter(selection: ArchiveRange, facility_ids: list[int]) -> list[Any]:
    conditions: list[Any] = [UplinkRow.facility_id.in_(facility_ids)]
    if selection.since is not None:
        conditions.append(UplinkRow.received_at >= selection.since)
    if selection.until is not None:
        conditions.append(UplinkRow.received_at < selection.until)
    return conditions


def export_archive(engine: Engine, out: TextIO, selection: ArchiveRange = ArchiveRange(),
                   progress: Progress | None = None) -> int:
    """Write the archive records of ``selection`` to ``out``; returns the number of uplinks."""
    with Session(engine) as session:
        facility_query = select(Facility).order_by(Facility.id)
        if selection.facility is not None:
            facility_query = facility_query.where(Facility.name == selection.facility)
        facilities = list(session.scalars(facility_query))
        names = {facility.id: facility.name for facility in facilities}
        for facility in facilities:
            out.write(_line({"kind": "facility", **{name: getattr(facility, name) for name in _FACILITY_FIELDS}}))
        badges = session.scalars(select(Badge).where(Badge.facility_id.in_(names)).order_by(Badge.id))
        dev_euis = {}
        for badge in badges:
            dev_euis[badge.id] = badge.dev_eui
            out.write(_line({"kind": "badge", "facility": names[badge.facility_id],
                             "first_seen_at": badge.first_seen_at.isoformat(),
                             **{name: getattr(badge, name) for name in _BADGE_FIELDS}}))
        conditions = _uplink_filter(selection, list(names))
        total = int(session.scalar(select(func.count()).select_from(UplinkRow).where(*conditions)) or 0)
        rows = session.execute(
            select(UplinkRow).where(*conditions).order_by(UplinkRow.received_at, UplinkRow.id)
            .execution_options(yield_per=_BATCH)
        ).scalars()
        done = 0
        for row in rows:
            out.write(_line({
                "kind": "uplink", "dev_eui": row.dev_eui if row.badge_id is None else dev_euis[row.badge_id],
                "facility": names[row.facility_id], "in_badge": row.badge_id is not None,
                "received_at": row.received_at.isoformat(),
                "day": row.day.isoformat(), "payload": base64.b64encode(row.payload).decode("ascii"),
                **{name: getattr(row, name) for name in _UPLINK_FIELDS},
            }))
            done += 1
            if progress is not None:
                progress(done, total)
    return done


def _line(record: dict[str, Any]) -> str:
    return json.dumps(record, separators=(",", ":"), ensure_ascii=False) + "\n"


def _records(lines: Iterable[str]) -> Iterator[dict[str, Any]]:
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError as error:
            raise ArchiveFormatError(f"line {number}: not JSON ({error})") from None
        if not isinstance(record, dict) or record.get("kind") not in ("facility", "badge", "uplink"):
            raise ArchiveFormatError(f"line {number}: not an archive record (kind facility, badge or uplink)")
        record["_line"] = number
        yield record


class _Importer:
    def __init__(self, engine: Engine) -> None:
        self._engine = engine
        self._insert = insert_ignore(
            engine.dialect, cast(Table, UplinkRow.__table__), {"id": next_uplink_id(engine.dialect)},
            ["dedup_key", "day"],
        ).returning(UplinkRow.id)
        self.facility_ids: dict[str, int] = {}
        self.badges: dict[str, tuple[int, int]] = {}  # dev_eui -> (badge id, facility id)
        self.report = ImportReport()

    def facility(self, session: Session, record: dict[str, Any]) -> None:
        existing = session.scalar(select(Facility).where(Facility.name == record["name"]))
        if existing is None:
            existing = Facility(**{name: record[name] for name in _FACILITY_FIELDS if name in record},
                                created_at=datetime.now(UTC))
            session.add(existing)
            session.flush()
            self.report.facilities += 1
        self.facility_ids[record["name"]] = existing.id

    def badge(self, session: Session, record: dict[str, Any]) -> None:
        existing = session.scalar(select(Badge).where(Badge.dev_eui == record["dev_eui"]))
        if existing is None:
            facility_id = self.facility_ids[record["facility"]]
            existing = Badge(facility_id=facility_id, first_seen_at=datetime.fromisoformat(record["first_seen_at"]),
                             **{name: record[name] for name in _BADGE_FIELDS if name in record})
            session.add(existing)
            session.flush()
            self.report.badges += 1
        self.badges[existing.dev_eui] = (existing.id, existing.facility_id)

    def uplinks(self, session: Session, records: list[dict[str, Any]]) -> None:
        partitions.ensure_days(self._engine, {date.fromisoformat(record["day"]) for record in records})
        connection = session.connection()
        for record in records:
            # A conflict (the device is another facility's badge) is archived in the claiming
            # facility under its DevEUI, outside any badge, as the pipeline stores it.
            in_badge = record.get("in_badge", True)
            badge_id = self.badges[record["dev_eui"]][0] if in_badge else None
            facility_id = self.facility_ids[record["facility"]]
            stored = connection.execute(self._insert, {
                "day": date.fromisoformat(record["day"]), "badge_id": badge_id, "facility_id": facility_id,
                "dev_eui": None if in_badge else record["dev_eui"],
                "received_at": datetime.fromisoformat(record["received_at"]),
                "payload": base64.b64decode(record["payload"]),
                **{name: record.get(name) for name in _UPLINK_FIELDS},
            }).scalar_one_or_none()
            if stored is None:
                self.report.duplicates += 1
            else:
                self.report.uplinks += 1


def import_archive(engine: Engine, lines: Iterable[str], progress: Progress | None = None) -> ImportReport:
    """Store the records of ``lines`` (an export) in the database of ``engine``."""
    importer = _Importer(engine)
    pending: list[dict[str, Any]] = []
    done = 0
    with Session(writer_engine(engine)) as session:
        def flush() -> None:
            nonlocal done
            session.commit()  # facilities and badges first: a new partition locks the tables it references
            if pending:
                importer.uplinks(session, pending)
                done += len(pending)
                pending.clear()
                session.commit()
            if progress is not None:
                progress(done, None)

        for record in _records(lines):
            try:
                if record["kind"] == "facility":
                    importer.facility(session, record)
                elif record["kind"] == "badge":
                    importer.badge(session, record)
                else:
                    pending.append(record)
                    if len(pending) >= _BATCH:
                        flush()
            except (KeyError, TypeError, ValueError) as error:
                raise ArchiveFormatError(f"line {record['_line']}: {type(error).__name__}: {error}") from None
        flush()
    return importer.report
