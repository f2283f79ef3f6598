"""Daily RANGE partitions of ``uplinks`` (by ``day``) and ``track_chunks`` (by ``t_start``) on
PostgreSQL: created on demand by the ingest pipeline, dropped whole by retention.

Why daily partitions: retention deletes by age, and dropping a partition is O(1) and leaves no
bloat, where a batched DELETE of 90-day-old rows of 10,000 badges would churn the busiest tables;
a day's partition of ``track_chunks`` also keeps the (badge_id, t_start) index of the hot day small.

Creation runs on its own AUTOCOMMIT connection, BEFORE the ingest transaction that needs it:
``CREATE TABLE ... PARTITION OF`` locks the parent, and a transaction that already touched the
parent would wait for itself on another connection. ``IF NOT EXISTS`` plus a retry on the
duplicate errors makes a concurrent creator (another worker, another process) harmless. Known
partitions are cached per engine, so the steady state costs one set lookup per uplink.

On SQLite every function here is a no-op (plain tables).
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, date, datetime, timedelta
from weakref import WeakKeyDictionary

from sqlalchemy import Connection, Engine, text
from sqlalchemy.exc import DBAPIError

log = logging.getLogger(__name__)

PARTITIONED_TABLES: tuple[str, ...] = ("uplinks", "track_chunks")
_NAME_RE = re.compile(r"^(?P<table>uplinks|track_chunks)_p(?P<day>\d{8})$")

# Keyed by the engine's pool: ``writer_engine`` copies of an engine share it (and its database).
_known: WeakKeyDictionary[object, set[tuple[str, date]]] = WeakKeyDictionary()
_lock = threading.Lock()


def partition_name(table: str, day: date) -> str:
    return f"{table}_p{day:%Y%m%d}"


def _bounds_sql(table: str, day: date) -> tuple[str, str]:
    following = day + timedelta(days=1)
    if table == "uplinks":
        return f"'{day.isoformat()}'", f"'{following.isoformat()}'"
    # timestamptz bounds: the UTC day.
    return f"'{day.isoformat()} 00:00:00+00'", f"'{following.isoformat()} 00:00:00+00'"


def existing_partitions(connection: Connection, table: str) -> dict[date, str]:
    """Partitions of ``table`` named by this module: day -> partition name."""
    rows = connection.execute(
        text(
            "SELECT c.relname FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid "
            "JOIN pg_class p ON p.oid = i.inhparent WHERE p.relname = :table"
        ),
        {"table": table},
    ).scalars()
    found: dict[date, str] = {}
    for name in rows:
        match = _NAME_RE.match(name)
        if match and match["table"] == table:
            found[datetime.strptime(match["day"], "%Y%m%d").date()] = name
    return found


def ensure_days(engine: Engine, days: set[date] | list[date]) -> None:
    """Make sure both partitioned tables have a partition for each of ``days``."""
    if engine.dialect.name != "postgresql" or not days:
        return
    with _lock:
        known = _known.setdefault(engine.pool, set())
        missing = [(table, day) for day in sorted(set(days)) for table in PARTITIONED_TABLES
                   if (table, day) not in known]
    if not missing:
        return
    with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as connection:
        if not known:  # first use in this process: learn what exists
            for table in PARTITIONED_TABLES:
                with _lock:
                    known.update((table, day) for day in existing_partitions(connection, table))
        for table, day in missing:
            if (table, day) in known:
                continue
            _create(connection, table, day)
            with _lock:
                known.add((table, day))


@contextmanager
def _lock_wait_bounded(connection: Connection) -> Iterator[None]:
    """The DDL's lock waits bounded (5 s), and only the DDL's: the setting is the session's, and
    the connection goes back to the engine's pool afterwards, where an ingest transaction would
    inherit it. It did (issue 11's soak): every batch on that connection gave up on a row lock
    after 5 s (a first-seen badge another transaction was inserting) and went one by one."""
    connection.execute(text("SET lock_timeout = '5s'"))
    try:
        yield
    finally:
        connection.execute(text("RESET lock_timeout"))


def _create(connection: Connection, table: str, day: date) -> None:
    low, high = _bounds_sql(table, day)
    ddl = (f'CREATE TABLE IF NOT EXISTS "{partition_name(table, day)}" PARTITION OF "{table}" '
           f"FOR VALUES FROM ({low}) TO ({high})")
    for attempt in range(3):
        try:
            # Do not queue behind a long reader for ever while blocking everybody queued behind us.
            with _lock_wait_bounded(connection):
                connection.execute(text(ddl))
            log.info("partition created", extra={"table": table, "day": day.isoformat()})
            return
        except DBAPIError as error:
            # A concurrent creator may win between IF NOT EXISTS and the catalog insert
            # (duplicate_table / unique_violation on pg_type); a lock timeout is retried.
            sqlstate = getattr(error.orig, "sqlstate", None)
            if sqlstate in ("42P07", "23505"):
                return
            if sqlstate == "55P03" and attempt < 2:
                log.warning("partition creation waited too long for a lock, retrying",
                            extra={"table": table, "day": day.isoformat()})
                continue
            raise


def utc_day(moment: datetime | float) -> date:
    if isinstance(moment, datetime):
        return moment.astimezone(UTC).date()
    return datetime.fromtimestamp(moment, tz=UTC).date()


def drop_partitions_before(engine: Engine, cutoff: date) -> list[str]:
    """Drop every daily partition wholly before ``cutoff`` (its day < cutoff); returns their names.

    For retention: the rows of a partition of day D are all older than D + 1 day.
    """
    if engine.dialect.name != "postgresql":
        return []
    dropped: list[str] = []
    with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as connection, \
            _lock_wait_bounded(connection):
        for table in PARTITIONED_TABLES:
            for day, name in sorted(existing_partitions(connection, table).items()):
                if day < cutoff:
                    connection.execute(text(f'DROP TABLE IF EXISTS "{name}"'))
                    dropped.append(name)
                    with _lock:
                        _known.get(engine.pool, set()).discard((table, day))
    if dropped:
        log.info("expired partitions dropped", extra={"partitions": dropped})
    return dropped


def iso(time_s: float) -> str:
    """RFC 3339 text of a Unix time (for messages), tolerant of absurd values."""
    try:
        return datetime.fromtimestamp(time_s, tz=UTC).isoformat().replace("+00:00", "Z")
    except (OverflowError, OSError, ValueError):
        return f"{time_s:.0f} (Unix seconds)"
