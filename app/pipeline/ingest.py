"""The ingest pipeline: one network-server message in, stored and processed in ONE transaction.

``Pipeline.ingest`` returns only after the commit, so an adapter that answers 2xx (or acks an
MQTT message) afterwards never loses an uplink. Per uplink:

1. Outside the transaction (no locks held): dedup key, payload decode, sanity check of t0, and
   the PostgreSQL day partitions the rows will go to.
2. In the transaction: the badge (get-or-create, then locked: ``SELECT ... FOR UPDATE`` on
   PostgreSQL; SQLite's single writer lock, taken at ``BEGIN IMMEDIATE``, behind a process lock);
   the raw row (``INSERT ... ON CONFLICT DO NOTHING`` on (dedup_key, day): a repeat is
   'duplicate' and nothing else happens); then one of
   - in order (ordering key past the badge's newest): filter restored from the badge row,
     one step, one chunk, badge updated: cost independent of the history size;
   - late, within ``settings.replay_window_s``: rewind to the checkpoint before it and replay,
     so that the track equals in-order processing bit for bit; the outcome carries the badge's
     recomputed newest point (``IngestOutcome.newest``) when that changed;
   - late beyond the window: archived with status 'late', not in the track (``badgetrack reprocess``
     puts it in).

A message whose DevEUI is a badge of another facility than the one it claims the device for
(``app.pipeline.ownership``) locks nothing and changes no badge: it is archived as ``conflict`` in
the claiming facility, and the webhook answers 409.

The dedup key is sha256(dev_eui | f_cnt | payload): a retry (or a second integration) repeats
all three; a re-joined badge restarts its frame counter but its payloads differ (t0 is in them).

A simulated uplink (``NetworkUplink.simulated``: The Things Stack's console *Simulate uplink*)
is archived with status 'simulated' and nothing else: not the badge row (battery, last uplink,
downlink route), not the track, not an alert, not the live stream; replays and reprocessing read
only 'processed' and 'late' rows. A facility with ``process_simulated_uplinks`` processes them
like real ones (their raw body keeps ``simulated: true``). Either way their dedup key has its own
suffix, so a simulated copy of a payload never makes the real uplink a duplicate.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from datetime import date, datetime, timedelta
from typing import Any, Literal, Protocol, cast

from sqlalchemy import (
    JSON,
    Connection,
    Dialect,
    Engine,
    Integer,
    Select,
    String,
    Table,
    any_,
    bindparam,
    func,
    literal_column,
    select,
    update,
)
from sqlalchemy.dialects import postgresql
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.engine import ALERT_BADGE_COLUMNS, AlertBadge, AlertEngine
from app.alerts.records import RaisedAlert
from app.common import metrics
from app.db import partitions
from app.db.engine import writer_engine
from app.db.models import Badge, Facility, FacilityApplication, NetworkEventRecord
from app.db.models import Uplink as UplinkRow
from app.db.sql import (
    DriverWrites,
    allocate_uplink_ids,
    driver_rows,
    driver_statement_and_rows,
    insert_ignore,
    next_uplink_id,
)
from app.pipeline.facilities import local_frame, resolve_facility
from app.pipeline.gnss_interval import interval_step
from app.pipeline.gnss_on_demand import FIX_BADGE_COLUMNS, FixBadge, FixOnDemand
from app.pipeline.ownership import DeviceConflict, StoredDevice, claimed_facility_id
from app.pipeline.replay import (
    CHUNK_INSERT,
    BadgeRunner,
    chain_end_values,
    decode_archived,
    delete_chunks,
    newest_point,
    position_values,
)
from app.settings import Settings
from app.tracks.archive import ArchivedUplink, archived_after, find_checkpoint
from app.tracks.chunks import TrackArrays
from fusion.config import FilterConfig
from fusion.geodesy import LocalFrame
from fusion.uplink import Uplink
from fusion.warmup import COLD_KERNELS_S, warm_up
from ingest.codec import UPLINK_F_PORT, DecodeError, decode_uplink
from ingest.messages import NetworkEvent, NetworkUplink

log = logging.getLogger(__name__)

Status = Literal["processed", "duplicate", "decode_error", "ignored", "late", "simulated", "event", "conflict"]
DAY_S = 86400.0
MAX_ATTEMPTS = 3  # deadlock / serialization failures are retried (PostgreSQL SQLSTATE 40P01, 40001)
_RETRYABLE_SQLSTATES = frozenset({"40P01", "40001"})

# The track points an ingest produced, geodetic, for the WebSocket stream and alerting.
LivePoints = TrackArrays


@dataclass(frozen=True)
class IngestOutcome:
    status: Status
    uplink_id: int | None
    dev_eui: str | None
    facility_id: int | None
    decoded: Uplink | None = None
    points: LivePoints = field(default_factory=TrackArrays.empty)
    replayed: bool = False  # a late uplink was put in its place (points: its own, recomputed)
    # Replays only: the badge's recomputed newest track point (one point) when the replay changed
    # it, else None; the live stream publishes it. Never older than
    # the badge's newest point, because it IS the badge's newest point once this commits.
    newest: LivePoints | None = None
    error: str | None = None
    badge_id: int | None = None
    # Alerts this uplink raised, committed with it; published and sent after the commit.
    alerts: tuple[RaisedAlert, ...] = ()
    # The badge was asked for a GNSS fix, recorded with this uplink; the
    # downlink goes out after the commit.
    fix_requested: bool = False
    # BADGETRACK_GNSS_POLICY=interval: the GNSS interval (command 0x01) to send the badge after the
    # commit (app.pipeline.gnss_interval), or None.
    gnss_interval_s: int | None = None


@dataclass(frozen=True)
class IngestRequest:
    """One message of a group-commit batch (``Pipeline.ingest_batch``), as its caller handed it in."""

    message: NetworkUplink | NetworkEvent
    key_facility_id: int | None = None
    started_s: float = field(default_factory=time.perf_counter)  # for the ingest duration metric


class _NotBatchable(Exception):  # noqa: N818 - control flow inside ingest_batch, never escapes it
    """These messages of the batch turned out not to fit the batched path: roll back, retry without them."""

    def __init__(self, indexes: list[int]) -> None:
        super().__init__(indexes)
        self.indexes = indexes


class _BadgeView:
    """A locked badge row as the batch's earlier uplinks of that badge left it (in memory): the
    row's values, then each uplink's badge ``changes`` applied in arrival order."""

    __slots__ = ("_values",)

    def __init__(self, values: dict[str, Any]) -> None:
        self._values = values

    def __getattr__(self, name: str) -> Any:
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(name) from None

    def apply(self, changes: dict[str, Any]) -> None:
        self._values.update(changes)


class ForeignDeviceError(PermissionError):
    """An ingest key of one facility presented a device that belongs, or maps, to another.

    Deployment ingest keys (no facility: the bootstrap ``BADGETRACK_INGEST_TOKEN``, or one an
    operator made) are the deployment's own network-server integration and route by application
    mapping; an ingest key of a facility (the default one included) feeds that facility only, so
    one tenant cannot write another's tracks.
    """


def _retryable_sqlstate(error: DBAPIError) -> str | None:
    """The SQLSTATE of a deadlock or serialization failure (the transaction may simply be run
    again), else None."""
    sqlstate = getattr(error.orig, "sqlstate", None)
    return sqlstate if sqlstate in _RETRYABLE_SQLSTATES else None


def dedup_key(dev_eui: str, f_cnt: int | None, payload: bytes, *, simulated: bool = False) -> str:
    """sha256 hex of device | frame counter (None -> 0: TTS omits a zero counter) | payload, with
    ``|simulated`` appended for a simulated uplink."""
    suffix = "|simulated" if simulated else ""
    return hashlib.sha256(f"{dev_eui.lower()}|{f_cnt or 0}|{payload.hex()}{suffix}".encode()).hexdigest()


class LockedBadge(AlertBadge, FixBadge, Protocol):
    """The locked badge row as the ingest reads it: what the pipeline itself needs (filter state,
    ordering key, newest fix, its facility's origin, the stored newest point), plus the state of
    each feature, declared by the feature (``AlertBadge``, ``FixBadge``). A Core row: no ORM
    identity map or attribute instrumentation on the hot path."""

    @property
    def last_fix_at(self) -> datetime | None: ...
    @property
    def filter_state(self) -> bytes | None: ...
    @property
    def filter_t0(self) -> int | None: ...
    @property
    def filter_time_s(self) -> float | None: ...
    @property
    def origin_lat(self) -> float | None: ...
    @property
    def origin_lon(self) -> float | None: ...
    @property
    def origin_alt_m(self) -> float | None: ...
    @property
    def position_heading_deg(self) -> float | None: ...
    # Ownership (app.pipeline.ownership): the badge's facility name and application, and the
    # facility the message's application is mapped to (None: not in facility_applications).
    @property
    def facility_name(self) -> str: ...
    @property
    def application_id(self) -> str | None: ...
    @property
    def mapped_facility_id(self) -> int | None: ...
    @property
    def gnss_policy_state(self) -> dict[str, Any] | None: ...
    @property
    def daily_downlink_budget(self) -> int: ...
    # Simulated uplinks (NetworkUplink.simulated): processed like real ones, or archived apart.
    @property
    def process_simulated_uplinks(self) -> bool: ...


_MAPPED_FACILITY = (
    select(FacilityApplication.facility_id)
    .where(FacilityApplication.application_id == bindparam("lock_application_id"))
    .scalar_subquery()
    .label("mapped_facility_id")
)


_PIPELINE_COLUMNS = (
    Badge.id, Badge.dev_eui, Badge.facility_id, Badge.last_uplink_at, Badge.last_fix_at, Badge.filter_state,
    Badge.filter_t0, Badge.filter_time_s, Facility.origin_lat, Facility.origin_lon, Facility.origin_alt_m,
    Badge.position_time, Badge.position_lat, Badge.position_lon, Badge.position_accuracy_m, Badge.position_heading_deg,
    Facility.name.label("facility_name"), Badge.application_id, _MAPPED_FACILITY, Facility.process_simulated_uplinks,
)


def _stored_position(badge: LockedBadge) -> tuple[Any, ...]:
    """The stored newest point, in ``_POSITION_COLUMNS`` order (what the live stream last showed;
    a replay publishes its recomputed newest point only when it differs)."""
    return (badge.position_time, badge.position_lat, badge.position_lon, badge.position_accuracy_m,
            badge.position_heading_deg)


def _device(badge: LockedBadge) -> StoredDevice:
    return StoredDevice(badge.facility_id, badge.facility_name, badge.application_id)


def _frame(badge: LockedBadge) -> LocalFrame | None:
    """The facility's frame as of the lock (None while it has no origin)."""
    if badge.origin_lat is None or badge.origin_lon is None:
        return None
    return local_frame(badge.origin_lat, badge.origin_lon, badge.origin_alt_m or 0.0)


_BADGES = cast(Table, Badge.__table__)
_UPLINKS = cast(Table, UplinkRow.__table__)
# One column per name: the features' columns overlap the pipeline's.
_LOCK_BADGE = (
    select(*{column.key: column for column in (*_PIPELINE_COLUMNS, *ALERT_BADGE_COLUMNS, *FIX_BADGE_COLUMNS,
                                                Badge.gnss_policy_state, Facility.daily_downlink_budget)}.values())
    .join(Facility, Facility.id == Badge.facility_id)
    .where(Badge.dev_eui == bindparam("lock_dev_eui"))
    .with_for_update(of=Badge)
)
# Group commit: every badge of a batch locked by one statement, in dev_eui order (two processes
# locking overlapping sets take the rows in the same order: no deadlock). With the mapped facility
# of the badge's stored application (``stored_mapped_facility_id``): a message of that application
# (nearly all of them) needs no other statement; another application is read by _MAPPED_FACILITIES.
_STORED_MAPPED_FACILITY = (
    select(FacilityApplication.facility_id)
    .where(FacilityApplication.application_id == Badge.application_id)
    .scalar_subquery()
    .label("stored_mapped_facility_id")
)


def _lock_badges(dialect: Dialect) -> Select[Any]:
    """One SQL text whatever the batch size (prepared once by psycopg, compiled once by
    ``driver_rows``; an ``IN (...)`` list would be a new statement per size): PostgreSQL
    ``dev_eui = ANY(:array)``, SQLite ``dev_eui IN (SELECT value FROM json_each(:json_list))``.
    PostgreSQL also draws ``new_uplink_ids``, ``:new_id_count`` ids from the uplinks' sequence for
    the batch's raw rows (an uncorrelated subquery: evaluated once, not per row), so that drawing
    them costs no round trip of its own. A batch whose badges are all new locks none and draws
    them apart."""
    postgres = dialect.name == "postgresql"
    new_ids = [
        select(func.array_agg(func.nextval("uplinks_id_seq")))
        .select_from(func.generate_series(1, bindparam("new_id_count", type_=Integer)))
        .scalar_subquery().label("new_uplink_ids")
    ] if postgres else []
    badges = (Badge.dev_eui == any_(bindparam("lock_dev_euis", type_=postgresql.ARRAY(String))) if postgres
              else Badge.dev_eui.in_(select(literal_column("value")).select_from(
                  func.json_each(bindparam("lock_dev_euis", type_=JSON)))))
    return (
        select(*[column for column in _LOCK_BADGE.selected_columns if column.key != "mapped_facility_id"],
               _STORED_MAPPED_FACILITY, *new_ids)
        .join(Facility, Facility.id == Badge.facility_id)
        .where(badges)
        .order_by(Badge.dev_eui)
        .with_for_update(of=Badge)
    )


# PostgreSQL: the batched path's prepared statements run their generic plans. Left to itself,
# the plan cache re-plans the lock statement on every execution at the batch sizes of a moderate
# rate (its generic plan is costed for 10 badges and 1,000 ids, so a custom plan for 2 badges
# looks cheaper every time): measured, 0 generic and 65 custom plans in 65 batches of 2, about
# 0.14 ms of the backend's CPU per batch spent planning (docs/storage.md). Every statement of
# this transaction has one plan whatever its parameters (an index lookup per badge, an INSERT, an
# UPDATE by id), so nothing is lost; LOCAL: the single path's and the API's statements keep the
# cache's own choice.
_GENERIC_PLANS = "SET LOCAL plan_cache_mode = force_generic_plan"

_MAPPED_FACILITIES = select(FacilityApplication.application_id, FacilityApplication.facility_id).where(
    FacilityApplication.application_id.in_(bindparam("application_ids", expanding=True)))
# Executed with the changed columns as parameters (the SET list follows the dictionary's keys).
_UPDATE_BADGE = update(_BADGES).where(_BADGES.c.id == bindparam("update_badge_id"))


@dataclass(frozen=True)
class _Prepared:
    """What can be decided about an uplink without the database."""

    status: Status  # processed (= decoded; may still turn out late) | decode_error | ignored
    decoded: Uplink | None
    error: str | None
    day: date
    dedup_key: str
    chunk_days: frozenset[date]


def _prepare(message: NetworkUplink, settings: Settings) -> _Prepared:
    received_s = message.received_at.timestamp()
    key = dedup_key(message.dev_eui, message.f_cnt, message.payload, simulated=message.simulated)
    reception_day = partitions.utc_day(message.received_at)
    if message.f_port != UPLINK_F_PORT or not message.payload:
        return _Prepared("ignored", None, None, reception_day, key, frozenset())
    try:
        uplink = decode_uplink(message.payload)
    except DecodeError as error:
        return _Prepared("decode_error", None, str(error), reception_day, key, frozenset())
    # An uplink outside [reception - behind limit, reception + tolerance] is a broken badge clock
    # (or a forged payload): storing it as a track would create absurd partitions (1970), and one
    # that ends in the future (255 segments of 6553.5 s) would move the badge's ordering key and
    # filter days ahead, so that every genuine uplink after it looked late. Its last badge time
    # (segments and fix) is what must not lie ahead; t0 is what must not lie too far behind.
    behind_limit_s = settings.replay_window_s + DAY_S
    ahead_limit_s = settings.uplink_future_tolerance_s
    end_s = max(uplink.end_s, uplink.fix_time_s or 0.0)
    if end_s > received_s + ahead_limit_s or uplink.t0 < received_s - behind_limit_s:
        what, when = ("end time", end_s) if end_s > received_s + ahead_limit_s else ("t0", float(uplink.t0))
        far = (
            f"{what} {partitions.iso(when)} is far from reception time {partitions.iso(received_s)}"
            f" (allowed: {ahead_limit_s:g} s ahead, {behind_limit_s / 3600:.0f} h behind)"
        )
        return _Prepared("decode_error", None, far, reception_day, key, frozenset())
    first = partitions.utc_day(float(uplink.t0))
    last = partitions.utc_day(end_s)
    days = frozenset(first + timedelta(days=n) for n in range((last - first).days + 1))
    return _Prepared("processed", uplink, None, first, key, days)


def _archive_row(
    message: NetworkUplink, prepared: _Prepared, *, facility_id: int, badge_id: int | None, dedup_key: str,
    status: str, error: str | None, dev_eui: str | None = None,
) -> dict[str, Any]:
    """The ``uplinks`` row of a raw uplink (its id drawn by the INSERT, or given by the batch)."""
    return {
        "day": prepared.day, "badge_id": badge_id, "facility_id": facility_id,
        "network": message.network, "received_at": message.received_at, "f_cnt": message.f_cnt,
        "f_port": message.f_port, "payload": message.payload, "raw": message.raw, "radio": message.radio or None,
        "dedup_key": dedup_key, "status": status, "error": error,
        "t0": prepared.decoded.t0 if prepared.decoded else None,
        "t_end": prepared.decoded.end_s if prepared.decoded else None,
        **({"dev_eui": dev_eui} if dev_eui is not None else {}),
    }


class Pipeline:
    """Stores and processes network-server messages; thread-safe, one instance per process."""

    def __init__(
        self, session_factory: sessionmaker[Session], settings: Settings, *, config: FilterConfig | None = None
    ) -> None:
        self._session_factory = session_factory
        self._settings = settings
        self._config = config
        self.alerts = AlertEngine(settings)
        self._fix_on_demand = FixOnDemand(settings)
        engine = session_factory.kw.get("bind")
        if not isinstance(engine, Engine):
            raise TypeError("Pipeline needs a sessionmaker bound to an Engine")
        self._engine = engine
        self._write_engine = writer_engine(engine)
        # SQLite has one writer at a time anyway; queueing on a Python lock instead of SQLite's
        # busy handler (sleep-and-retry) keeps latency low. PostgreSQL locks per badge row.
        self._sqlite_lock = threading.Lock() if engine.dialect.name == "sqlite" else None
        # Built once: executed with a parameter dictionary per uplink (no per-call statement
        # construction); the id comes from inside the INSERT (no separate nextval round trip).
        self._insert_uplink = insert_ignore(
            engine.dialect, _UPLINKS, {"id": next_uplink_id(engine.dialect)}, ["dedup_key", "day"]
        ).returning(_UPLINKS.c.id)
        # A batch's rows, with ids drawn beforehand (by the lock statement on PostgreSQL, else
        # allocate_uplink_ids), as one executemany: one SQL text, which psycopg 3 prepares once
        # and pipelines. (Measured, not kept: the ids drawn by the INSERT itself, RETURNING them:
        # SQLAlchemy then builds a multi-row VALUES text per execution, and the batch cost 2 % more
        # CPU, not less; docs/storage.md.) The row count tells the common case (all inserted) from
        # a repeat of a stored uplink.
        self._insert_uplinks = insert_ignore(engine.dialect, _UPLINKS, {}, ["dedup_key", "day"])
        self._insert_badges = insert_ignore(engine.dialect, _BADGES, {}, ["dev_eui"])
        self._lock_badges = _lock_badges(engine.dialect)
        self._draws_ids = engine.dialect.name == "postgresql"  # the lock draws the raw rows' ids

    def _lock_parameters(self, dev_euis: list[str], new_ids: int) -> dict[str, Any]:
        """``_lock_badges``'s parameters: the badges, and (PostgreSQL) how many uplink ids to draw."""
        return {"lock_dev_euis": dev_euis, "new_id_count": new_ids} if self._draws_ids else {"lock_dev_euis": dev_euis}

    @property
    def settings(self) -> Settings:
        return self._settings

    def warm_up(self) -> None:
        """Load the filter's compiled kernels now (``fusion.warmup``): at start-up, before the
        first uplink would load them inside its transaction, holding its badges' row locks (with
        numba's cache cold, for tens of seconds)."""
        seconds = warm_up(self._config)
        if seconds > COLD_KERNELS_S:
            log.warning("filter kernels compiled at start-up: numba's cache was cold or unwritable"
                        " (NUMBA_CACHE_DIR, docs/operations.md)", extra={"seconds": round(seconds, 1)})
        else:
            log.info("filter kernels loaded", extra={"seconds": round(seconds, 2)})

    @property
    def dialect_name(self) -> str:
        return self._engine.dialect.name

    @contextmanager
    def _transaction(self) -> Iterator[Session]:
        with self._sqlite_lock or nullcontext():
            with self._session_factory(bind=self._write_engine) as session, session.begin():
                yield session

    def _retrying(self, work: Callable[[Session], IngestOutcome]) -> IngestOutcome:
        for attempt in range(1, MAX_ATTEMPTS + 1):
            try:
                with self._transaction() as session:
                    return work(session)
            except DBAPIError as error:
                if (sqlstate := _retryable_sqlstate(error)) and attempt < MAX_ATTEMPTS:
                    log.warning("ingest transaction retried", extra={"sqlstate": sqlstate, "attempt": attempt})
                    continue
                raise
        raise AssertionError("unreachable")

    # ------------------------------------------------------------------ entry point

    def ingest(self, message: NetworkUplink | NetworkEvent, *, key_facility_id: int | None = None) -> IngestOutcome:
        started_s = time.perf_counter()
        if isinstance(message, NetworkEvent):
            outcome = self._retrying(lambda session: self._event(session, message, key_facility_id))
        else:
            prepared = _prepare(message, self._settings)
            partitions.ensure_days(self._engine, {prepared.day} | set(prepared.chunk_days))
            outcome = self._retrying(lambda session: self._uplink(session, message, prepared, key_facility_id))
            log.debug("uplink ingested", extra={"dev_eui": message.dev_eui, "status": outcome.status,
                                                "uplink_id": outcome.uplink_id, "replayed": outcome.replayed})
        metrics.record_ingest(message.network, outcome.status, time.perf_counter() - started_s, len(outcome.points))
        return outcome

    # ------------------------------------------------------------------ batches (group commit)

    def ingest_batch(self, requests: Sequence[IngestRequest]) -> list[IngestOutcome | Exception]:
        """Ingest several messages, the common ones in ONE transaction; one result per request,
        in order: its outcome, or the exception ``ingest`` would have raised for it.

        Returns after every commit that holds one of them (``app.pipeline.group_commit`` answers
        each caller then). The batched path takes the common case: an uplink that decodes, of a
        badge that exists (or is created here, in bulk) and that this message may feed, in order
        (past the badge's newest, counting the batch's earlier uplinks of that badge). For those:
        one lock statement over the batch's badges in dev_eui order, the filter steps in arrival
        order against the in-memory badge state, then the raw rows, the chunks and the badge
        updates (on PostgreSQL in one pipeline: ``DriverWrites``), one commit. Everything else (late
        uplinks, duplicates, decode errors, simulated uplinks, events, conflicts), and every later
        message of the same badge in the batch (per-badge order), is then ingested one by one by
        ``ingest``, the exact single path. If the batch's transaction fails, nothing of it is
        stored and every message is ingested one by one: a bad message fails alone.
        """
        results: list[IngestOutcome | Exception | None] = [None] * len(requests)
        prepared = {index: _prepare(request.message, self._settings) for index, request in enumerate(requests)
                    if isinstance(request.message, NetworkUplink)}
        forced: set[int] = set()  # found not to fit the batched path (a stored dedup key): one by one
        batched: dict[int, IngestOutcome] = {}
        fixes: list[tuple[int, int, int]] = []
        try:
            partitions.ensure_days(self._engine, {day for item in prepared.values()
                                                  for day in (item.day, *item.chunk_days)})
            for attempt in range(1, MAX_ATTEMPTS + len(requests) + 1):
                try:
                    with self._transaction() as session:
                        batched, refused, fixes = self._batch(session, requests, prepared, forced)
                    break
                except _NotBatchable as reclassify:
                    if not reclassify.indexes:
                        raise RuntimeError("the batch's insert count does not add up") from None
                    forced.update(reclassify.indexes)
                except DBAPIError as error:
                    if (sqlstate := _retryable_sqlstate(error)) and attempt < MAX_ATTEMPTS:
                        log.warning("ingest batch retried", extra={"sqlstate": sqlstate, "attempt": attempt})
                        continue
                    raise
            else:
                raise RuntimeError("ingest batch retried too often")
        except Exception as error:  # noqa: BLE001 - the batch is rolled back; each message gets its own answer
            # No traceback here: the one-by-one ingest raises the same error to the caller of the
            # message that causes it, which reports it (a database outage is a 503, not a bug).
            log.warning("ingest batch failed, its messages are ingested one by one",
                        extra={"batch_size": len(requests), "error": repr(error)[:500]})
            batched, refused, fixes = {}, {}, []
        for used, rejected, reinitialised in fixes:  # committed: counted once, whatever was rolled back before
            metrics.record_fixes(used=used, rejected=rejected, reinitialised=reinitialised)
        for index, outcome in batched.items():
            results[index] = outcome
            metrics.record_ingest(requests[index].message.network, outcome.status,
                                  time.perf_counter() - requests[index].started_s, len(outcome.points))
        for index, refusal in refused.items():
            results[index] = refusal
        for index, request in enumerate(requests):
            if results[index] is None:  # in arrival order: per-badge order kept
                try:
                    results[index] = self.ingest(request.message, key_facility_id=request.key_facility_id)
                except Exception as error:  # noqa: BLE001 - handed to that message's caller
                    results[index] = error
        return cast(list[IngestOutcome | Exception], results)

    def _batch(
        self, session: Session, requests: Sequence[IngestRequest], prepared: dict[int, _Prepared], forced: set[int],
    ) -> tuple[dict[int, IngestOutcome], dict[int, Exception], list[tuple[int, int, int]]]:
        """The batched path in the open transaction: (outcomes of the batched messages, the
        messages refused with ForeignDeviceError, the fix counts of its steps, to be recorded once
        it has committed); the rest is left to ``ingest``."""
        connection = session.connection()
        refused: dict[int, Exception] = {}
        candidates = [
            index for index, request in enumerate(requests)
            if index not in forced and isinstance(request.message, NetworkUplink) and not request.message.simulated
            and prepared[index].status == "processed"
        ]
        if not candidates:
            return {}, refused, []
        uplinks = {index: cast(NetworkUplink, requests[index].message) for index in candidates}
        dev_euis = sorted({uplinks[index].dev_eui.lower() for index in candidates})
        lock = self._lock_parameters(dev_euis, len(candidates))
        # PostgreSQL: the SET LOCAL and the lock in one round trip (with BEGIN when it is still due).
        locked = (driver_statement_and_rows(connection, _GENERIC_PLANS, self._lock_badges, lock) if self._draws_ids
                  else driver_rows(connection, self._lock_badges, lock))
        rows = {row.dev_eui: row for row in locked}
        drawn: list[int] = (locked[0].new_uplink_ids or []) if locked and self._draws_ids else []
        # Application -> mapped facility (None: not mapped): the locked badges' own applications
        # came with the lock; any other (a device moved to another application, a first-seen
        # badge's) is read here.
        mapped: dict[str, int | None] = {row.application_id: row.stored_mapped_facility_id
                                         for row in rows.values() if row.application_id is not None}
        application_ids = sorted({application_id for index in candidates
                                  if (application_id := uplinks[index].application_id)
                                  and application_id not in mapped})
        if application_ids:
            mapped.update({row.application_id: row.facility_id for row in
                           connection.execute(_MAPPED_FACILITIES, {"application_ids": application_ids})})
        creators = self._create_badges(session, requests, [index for index in candidates
                                                           if uplinks[index].dev_eui.lower() not in rows],
                                       rows, refused)
        # Arrival order: which messages take the batched path.
        views: dict[str, _BadgeView] = {}
        order_key: dict[str, tuple[float, float]] = {}
        held: set[str] = set()  # badges with an earlier message left to the single path
        dedup_keys: set[str] = set()
        chosen: list[int] = []
        for index, request in enumerate(requests):
            dev_eui = request.message.dev_eui.lower() if request.message.dev_eui else None
            if index in refused:
                continue
            row = rows.get(dev_eui) if dev_eui is not None and index in uplinks else None
            if row is None or dev_eui in held or prepared[index].dedup_key in dedup_keys or \
                    not self._claims_badge(session, index, request, row, mapped, refused,
                                           created=creators.get(dev_eui or "") == index):
                if dev_eui is not None and index not in refused:
                    held.add(dev_eui)
                continue
            assert dev_eui is not None
            decoded = prepared[index].decoded
            assert decoded is not None
            newest = order_key.get(dev_eui, (row.filter_t0, row.filter_time_s))
            if newest[0] is not None and newest[1] is not None and (decoded.t0, decoded.end_s) < newest:
                held.add(dev_eui)  # late: replayed by the single path
                continue
            order_key[dev_eui] = (decoded.t0, decoded.end_s)
            dedup_keys.add(prepared[index].dedup_key)
            views.setdefault(dev_eui, _BadgeView(row._asdict()))
            chosen.append(index)
        if not chosen:
            return {}, refused, []
        # The steps in arrival order, then the three writes (raw rows, chunks, badge rows) in one
        # pipeline. The steps read nothing the raw rows hold (an in-order step starts from the
        # badge row; the alert rules read geofence states and alerts), so their rows can wait
        # for the end; a step's own statements (alerts) run through SQLAlchemy, outside the pipeline.
        ids = drawn[:len(chosen)] if len(drawn) >= len(chosen) else allocate_uplink_ids(connection, len(chosen))
        chunks: list[dict[str, Any]] = []
        fixes: list[tuple[int, int, int]] = []
        changes: dict[int, dict[str, Any]] = {}
        outcomes: dict[int, IngestOutcome] = {}
        for index, uplink_id in zip(chosen, ids, strict=True):
            view = views[uplinks[index].dev_eui.lower()]
            decoded = prepared[index].decoded
            assert decoded is not None
            current = _Ingesting(session, cast(LockedBadge, view), uplinks[index], prepared[index], uplink_id,
                                 chunk_sink=chunks, fix_sink=fixes)
            outcomes[index] = self._in_order(current, decoded)
            view.apply(current.changes)
            changes.setdefault(view.id, {}).update(current.changes)
        archived = [_archive_row(uplinks[index], prepared[index], facility_id=views[dev_eui].facility_id,
                                 badge_id=views[dev_eui].id, dedup_key=prepared[index].dedup_key,
                                 status="processed", error=None, dev_eui=None) | {"id": uplink_id}
                    for index, uplink_id in zip(chosen, ids, strict=True)
                    for dev_eui in (uplinks[index].dev_eui.lower(),)]
        by_columns: dict[tuple[str, ...], list[dict[str, Any]]] = {}
        for badge_id, values in changes.items():
            by_columns.setdefault(tuple(sorted(values)), []).append({**values, "update_badge_id": badge_id})
        with DriverWrites(connection) as writes:
            raw = writes.executemany(self._insert_uplinks, archived)
            writes.executemany(CHUNK_INSERT, chunks)
            for parameters in by_columns.values():
                writes.executemany(_UPDATE_BADGE, parameters)
        if writes.counts[raw] != len(archived):
            # A repeat of an uplink stored earlier (rare: it would be behind the badge's newest):
            # roll back, and the single path says 'duplicate'.
            inserted = set(connection.execute(select(_UPLINKS.c.id).where(_UPLINKS.c.id.in_(ids))).scalars())
            raise _NotBatchable([index for index, uplink_id in zip(chosen, ids, strict=True)
                                 if uplink_id not in inserted])
        return outcomes, refused, fixes

    def _create_badges(
        self, session: Session, requests: Sequence[IngestRequest], indexes: list[int], rows: dict[str, Any],
        refused: dict[int, Exception],
    ) -> dict[str, int]:
        """Create the batch's first-seen badges in one INSERT and lock them; ``rows`` gains them.

        Returns, per created badge, the index of the message that created it (the single path's
        first message, whose facility it gets); a message whose key may not feed the facility
        its badge would get is refused (``refused``) and creates nothing.
        """
        facilities: dict[tuple[str | None, int | None], Facility] = {}
        creators: dict[str, int] = {}
        values: dict[str, dict[str, Any]] = {}
        for index in indexes:
            message = cast(NetworkUplink, requests[index].message)
            dev_eui = message.dev_eui.lower()
            if dev_eui in values:
                continue
            key_facility_id = requests[index].key_facility_id
            where = (message.application_id, key_facility_id)
            if where not in facilities:
                facilities[where] = resolve_facility(session, message.application_id, self._settings,
                                                     key_facility_id=key_facility_id)
            facility = facilities[where]
            try:
                self._check_key_scope(facility.id, key_facility_id)
            except ForeignDeviceError as error:
                refused[index] = error
                continue
            creators[dev_eui] = index
            values[dev_eui] = {
                "dev_eui": dev_eui, "facility_id": facility.id, "active": True, "network": message.network,
                "application_id": message.application_id, "display_name": message.device_name,
                "first_seen_at": message.received_at,
            }
        if not values:
            return {}
        connection = session.connection()
        connection.execute(self._insert_badges, [values[dev_eui] for dev_eui in sorted(values)])
        for row in driver_rows(connection, self._lock_badges, self._lock_parameters(sorted(values), 0)):
            if row.facility_id != values[row.dev_eui]["facility_id"]:
                creators.pop(row.dev_eui)  # another facility's message created it first: the single path
                continue
            rows[row.dev_eui] = row
            log.info("badge first seen", extra={"dev_eui": row.dev_eui, "facility_id": row.facility_id})
        return creators

    def _claims_badge(
        self, session: Session, index: int, request: IngestRequest, row: Any, mapped: dict[str, int | None],
        refused: dict[int, Exception], *, created: bool,
    ) -> bool:
        """Whether this message feeds the locked badge ``row`` (``ownership``); False for a
        conflict (left to the single path, which archives it); a key that may not deliver to the
        claimed facility is recorded in ``refused``. The message that created the badge in this
        batch claims it by construction (as on the single path)."""
        if created:
            return True
        message = cast(NetworkUplink, request.message)
        claimed = claimed_facility_id(
            session, self._settings, StoredDevice(row.facility_id, row.facility_name, row.application_id),
            application_id=message.application_id,
            mapped_facility_id=mapped.get(message.application_id) if message.application_id else None,
            key_facility_id=request.key_facility_id)
        try:
            self._check_key_scope(claimed, request.key_facility_id)
        except ForeignDeviceError as error:
            refused[index] = error
            return False
        return bool(claimed == row.facility_id)

    # ------------------------------------------------------------------ events

    @staticmethod
    def _check_key_scope(facility_id: int, key_facility_id: int | None) -> None:
        if key_facility_id is not None and key_facility_id != facility_id:
            raise ForeignDeviceError("this ingest key's facility does not own the device")

    def _event(self, session: Session, message: NetworkEvent, key_facility_id: int | None) -> IngestOutcome:
        badge = None
        if message.dev_eui:
            badge = session.scalars(
                select(Badge).where(Badge.dev_eui == message.dev_eui.lower()).with_for_update()
            ).one_or_none()
        conflict: DeviceConflict | None = None
        if badge is not None:
            facility_name = session.scalar(select(Facility.name).where(Facility.id == badge.facility_id))
            mapped = session.scalar(select(FacilityApplication.facility_id).where(
                FacilityApplication.application_id == message.application_id)) if message.application_id else None
            facility_id = claimed_facility_id(
                session, self._settings, StoredDevice(badge.facility_id, facility_name or "", badge.application_id),
                application_id=message.application_id, mapped_facility_id=mapped, key_facility_id=key_facility_id)
            if facility_id != badge.facility_id:
                conflict = DeviceConflict(badge.dev_eui, message.application_id, facility_id)
                badge = None  # kept as the claiming facility's event, applied to no badge
        else:
            facility_id = resolve_facility(session, message.application_id, self._settings,
                                           key_facility_id=key_facility_id).id
        self._check_key_scope(facility_id, key_facility_id)
        raised: list[RaisedAlert] = []
        if badge is not None and message.battery_pct is not None:
            badge.battery_pct = message.battery_pct
            changes: dict[str, Any] = {}
            raised = self.alerts.on_battery(session.connection(), badge, message.battery_pct, message.received_at,
                                            source="network", changes=changes)
            for name, value in changes.items():
                setattr(badge, name, value)
        record = NetworkEventRecord(
            network=message.network, event=message.event, dev_eui=message.dev_eui, facility_id=facility_id,
            received_at=message.received_at, raw=message.raw,
        )
        session.add(record)
        session.flush()
        if conflict is not None:
            log.warning("network event of a badge of another facility, kept apart",
                        extra={"dev_eui": conflict.dev_eui, "claimed_facility_id": facility_id})
            return IngestOutcome("conflict", None, message.dev_eui, facility_id, error=conflict.reason)
        return IngestOutcome("event", None, message.dev_eui, facility_id, badge_id=badge.id if badge else None,
                             alerts=tuple(raised))

    # ------------------------------------------------------------------ uplinks

    def _lock_badge(
        self, session: Session, message: NetworkUplink, key_facility_id: int | None
    ) -> LockedBadge | DeviceConflict:
        """Get-or-create the badge and lock its row, with its facility's origin, in one query; or
        the conflict when the DevEUI is a badge of another facility than the message claims.

        ``FOR UPDATE OF badges``: only the badge row is locked (the joined facility row is shared
        by every badge of the facility and must not serialise them). Reading the origin here, in
        the same round trip, keeps the frame exact without any cache to invalidate (the facilities
        API may move an origin while no badge has filter state). A NULL origin is read again by
        the caller (see ``_uplink``: the join is not re-read after a lock wait).
        """
        dev_eui = message.dev_eui.lower()
        connection = session.connection()
        lock = {"lock_dev_eui": dev_eui, "lock_application_id": message.application_id}
        row = connection.execute(_LOCK_BADGE, lock).one_or_none()
        if row is not None:
            badge = cast(LockedBadge, row)  # the row has every column the protocol names
            claimed = claimed_facility_id(
                session, self._settings, _device(badge), application_id=message.application_id,
                mapped_facility_id=badge.mapped_facility_id, key_facility_id=key_facility_id)
            self._check_key_scope(claimed, key_facility_id)
            return badge if claimed == badge.facility_id else DeviceConflict(dev_eui, message.application_id, claimed)
        facility = resolve_facility(session, message.application_id, self._settings, key_facility_id=key_facility_id)
        self._check_key_scope(facility.id, key_facility_id)
        session.execute(insert_ignore(session, _BADGES, {
            "dev_eui": dev_eui, "facility_id": facility.id, "active": True, "network": message.network,
            "application_id": message.application_id, "display_name": message.device_name,
            "first_seen_at": message.received_at,
        }, ["dev_eui"]))
        badge = cast(LockedBadge, connection.execute(_LOCK_BADGE, lock).one())
        if badge.facility_id != facility.id:  # another facility's message created it first, concurrently
            return DeviceConflict(dev_eui, message.application_id, facility.id)
        log.info("badge first seen", extra={"dev_eui": dev_eui, "facility_id": badge.facility_id})
        return badge

    def _archive(
        self, connection: Connection, message: NetworkUplink, prepared: _Prepared, *, facility_id: int,
        badge_id: int | None, dedup_key: str, status: str, error: str | None, dev_eui: str | None = None,
    ) -> tuple[int, bool]:
        """Insert the raw uplink unless its dedup key is stored already: (its id, whether it is new)."""
        inserted = connection.execute(self._insert_uplink, _archive_row(
            message, prepared, facility_id=facility_id, badge_id=badge_id, dedup_key=dedup_key, status=status,
            error=error, dev_eui=dev_eui)).scalar_one_or_none()
        if inserted is not None:
            return int(inserted), True
        existing = connection.execute(
            select(UplinkRow.id).where(UplinkRow.dedup_key == dedup_key, UplinkRow.day == prepared.day)
        ).scalar_one()
        return int(existing), False

    def _archive_conflict(
        self, connection: Connection, message: NetworkUplink, prepared: _Prepared, conflict: DeviceConflict
    ) -> IngestOutcome:
        """Archive the raw uplink in the claiming facility, with no badge (a repeat: 'conflict' again)."""
        facility_id = conflict.claimed_facility_id
        # Apart from the other facility's rows of the same uplink: both are kept.
        key = hashlib.sha256(f"conflict|{facility_id}|{prepared.dedup_key}".encode()).hexdigest()
        uplink_id, new = self._archive(connection, message, prepared, facility_id=facility_id, badge_id=None,
                                       dedup_key=key, status="conflict", error=conflict.reason,
                                       dev_eui=conflict.dev_eui)
        if new:
            log.warning("uplink of a badge of another facility, archived as a conflict",
                        extra={"dev_eui": conflict.dev_eui, "application_id": conflict.application_id,
                               "claimed_facility_id": facility_id, "uplink_id": uplink_id})
        return IngestOutcome("conflict", uplink_id, conflict.dev_eui, facility_id, error=conflict.reason)

    def _uplink(
        self, session: Session, message: NetworkUplink, prepared: _Prepared, key_facility_id: int | None
    ) -> IngestOutcome:
        """Archive the raw uplink, then take the one path its place in the badge's order asks for."""
        locked = self._lock_badge(session, message, key_facility_id)
        connection = session.connection()
        if isinstance(locked, DeviceConflict):
            return self._archive_conflict(connection, message, prepared, locked)
        badge = locked
        apart = message.simulated and not badge.process_simulated_uplinks
        uplink_id, new = self._archive(connection, message, prepared, facility_id=badge.facility_id,
                                       badge_id=badge.id, dedup_key=prepared.dedup_key,
                                       status="simulated" if apart else prepared.status, error=prepared.error)
        if not new:
            return IngestOutcome("duplicate", uplink_id, badge.dev_eui, badge.facility_id, prepared.decoded,
                                 badge_id=badge.id)
        if apart:
            log.info("simulated uplink archived apart", extra={"dev_eui": badge.dev_eui, "uplink_id": uplink_id})
            return IngestOutcome("simulated", uplink_id, badge.dev_eui, badge.facility_id, error=prepared.error,
                                 badge_id=badge.id)
        current = _Ingesting(session, badge, message, prepared, uplink_id)
        uplink = prepared.decoded
        if uplink is None:
            if prepared.status == "decode_error":
                log.info("uplink payload did not decode", extra={"dev_eui": badge.dev_eui, "error": prepared.error})
            return self._finish(current, prepared.status)
        if badge.filter_t0 is None or badge.filter_time_s is None or \
                (uplink.t0, uplink.end_s) >= (badge.filter_t0, badge.filter_time_s):
            return self._in_order(current, uplink)
        behind_s = badge.filter_time_s - uplink.t0
        if behind_s > self._settings.replay_window_s:
            return self._archived_as_late(current, behind_s)
        return self._replayed(current, uplink, behind_s)

    def _in_order(self, current: _Ingesting, uplink: Uplink) -> IngestOutcome:
        """One filter step from the badge's stored state; the GNSS-on-demand decision on its result."""
        badge = current.badge
        result = self._runner(current).step(badge.filter_state, current.uplink_id, uplink)
        current.changes.update(chain_end_values(badge.last_fix_at, [result], newest_status=True))
        # The newest point's radius; without new points the stored one (None: no position yet).
        points = result.arrays
        fix_requested, gnss_interval_s = False, None
        if self._settings.gnss_policy == "interval":
            if self._settings.fix_on_demand and badge.active:
                gnss_interval_s, current.changes["gnss_policy_state"] = interval_step(
                    self._settings, self._config, state=badge.gnss_policy_state, state_after=result.state_after,
                    uplink=uplink, target_m=badge.accuracy_target_m, daily_budget=badge.daily_downlink_budget,
                    received_at=current.message.received_at,
                )
        else:
            fix_requested = self._fix_on_demand.wants_fix(
                active=badge.active, target_m=badge.accuracy_target_m,
                newest_accuracy_m=float(points.accuracy_m[-1]) if len(points) else badge.position_accuracy_m,
                walking=any(segment.steps for segment in uplink.segments),
                last_request_at=badge.fix_requested_at,
                last_fix_at=current.changes.get("last_fix_at", badge.last_fix_at),
                received_at=current.message.received_at,
            )
        if fix_requested:
            current.changes["fix_requested_at"] = current.message.received_at
        return self._finish(current, "processed", points=points, alert_points=points, in_order=True,
                            fix_requested=fix_requested, gnss_interval_s=gnss_interval_s)

    def _archived_as_late(self, current: _Ingesting, behind_s: float) -> IngestOutcome:
        """Too far behind the badge's newest to replay: kept in the archive as 'late', out of the track."""
        current.session.connection().execute(
            update(_UPLINKS)
            .where(_UPLINKS.c.id == current.uplink_id, _UPLINKS.c.day == current.prepared.day)
            .values(status="late")
        )
        log.info("uplink too late to replay, archived", extra={"dev_eui": current.badge.dev_eui, "behind_s": behind_s})
        return self._finish(current, "late")

    def _replayed(self, current: _Ingesting, uplink: Uplink, behind_s: float) -> IngestOutcome:
        """Rewind to the checkpoint before the uplink and replay every stored uplink after it with it."""
        session, badge, uplink_id = current.session, current.badge, current.uplink_id
        archived = ArchivedUplink(uplink_id, current.prepared.day, uplink.t0, uplink.end_s,
                                  current.message.payload, "processed")
        checkpoint, state = find_checkpoint(session, badge.id, archived.key)
        following = [item for item in archived_after(session, badge.id, checkpoint.key if checkpoint else None)
                     if item.id != uplink_id]
        delete_chunks(session, badge.id, following)
        steps, _failed = decode_archived(session, following)
        steps.append((uplink_id, uplink))
        order = {item.id: item.key for item in [*following, archived]}
        steps.sort(key=lambda step: order[step[0]])
        results = self._runner(current).run(state, steps)
        current.changes.update(chain_end_values(badge.last_fix_at, results, newest_status=False))
        newest = _changed_newest(_stored_position(badge), newest_point(results))
        own = next(result for result in results if result.uplink_id == uplink_id)
        log.info("late uplink replayed", extra={"dev_eui": badge.dev_eui, "behind_s": behind_s,
                                                "replayed": len(results), "newest_changed": newest is not None})
        return self._finish(current, "processed", points=own.arrays, replayed=True, newest=newest,
                            alert_points=TrackArrays.concat([result.arrays for result in results]))

    def _runner(self, current: _Ingesting) -> BadgeRunner:
        facility = None
        frame = _frame(current.badge)
        if frame is None:
            # Read again, in a statement of its own: the lock query's snapshot predates its wait
            # for the badge row, and PostgreSQL re-reads only the locked (badge) row after the
            # wait, not the joined facility. The transaction that held the lock may just have set
            # the facility's first origin. Only while the facility has no origin (rare).
            facility = current.session.get(Facility, current.badge.facility_id, populate_existing=True)
        return BadgeRunner(current.session, current.badge, facility, self._config, frame=frame,
                           chunk_sink=current.chunk_sink, fix_sink=current.fix_sink)

    def _finish(self, current: _Ingesting, status: Status, *, alert_points: TrackArrays | None = None,
                in_order: bool = False, **extra: Any) -> IngestOutcome:
        """Every path's end: the alert rules on what it produced, then ONE update of the badge row."""
        badge, message, prepared = current.badge, current.message, current.prepared
        connection = current.session.connection()
        raised = self.alerts.on_uplink(
            connection, badge, received_at=message.received_at, changes=current.changes,
            uplink=prepared.decoded if status in ("processed", "late") else None,
            points=alert_points if alert_points is not None else TrackArrays.empty(), in_order=in_order,
        )
        if current.chunk_sink is None:  # batched: the batch writes the badge row (ingest_batch)
            connection.execute(_UPDATE_BADGE, {**current.changes, "update_badge_id": badge.id})
        return IngestOutcome(status, current.uplink_id, badge.dev_eui, badge.facility_id, prepared.decoded,
                             error=prepared.error, badge_id=badge.id, alerts=tuple(raised), **extra)


@dataclass
class _Ingesting:
    """One uplink on its way through ``Pipeline._uplink``: its locked badge, its archived row, and
    every column the badge row gets for it (``changes``, written by ONE UPDATE at the end)."""

    session: Session
    badge: LockedBadge
    message: NetworkUplink
    prepared: _Prepared
    uplink_id: int
    # Group commit (``Pipeline.ingest_batch``): chunk rows are collected here and the badge row is
    # written once per batch by the caller, instead of per uplink. None: written at once.
    chunk_sink: list[dict[str, Any]] | None = None
    # Group commit: the steps' fix counts, recorded by ``ingest_batch`` once the batch has committed
    # (a batch rolled back and ingested again would count them twice). None: recorded at once.
    fix_sink: list[tuple[int, int, int]] | None = None
    changes: dict[str, Any] = field(init=False)

    def __post_init__(self) -> None:
        message = self.message
        self.changes = {"network": message.network}
        if self.badge.last_uplink_at is None or message.received_at > self.badge.last_uplink_at:
            self.changes["last_uplink_at"] = message.received_at
        if message.application_id:
            self.changes["application_id"] = message.application_id
        if message.downlink is not None:
            self.changes["downlink_push_url"] = message.downlink.push_url
            self.changes["downlink_api_key"] = message.downlink.api_key
        if message.mqtt_push_topic is not None:
            self.changes["downlink_mqtt_topic"] = message.mqtt_push_topic


_POSITION_COLUMNS = (Badge.position_time, Badge.position_lat, Badge.position_lon, Badge.position_accuracy_m,
                     Badge.position_heading_deg)


def _changed_newest(before: tuple[Any, ...], newest: LivePoints | None) -> LivePoints | None:
    """``newest`` if it differs from the stored position ``before``, else None.

    Compared in stored form (``position_values``) on every published field: a replay that leaves
    the newest point exactly as it was (bit-exact replay of unchanged history) publishes nothing,
    and one that moves it, re-times it or changes its accuracy or heading publishes it once.
    """
    if newest is None:
        return None
    values = position_values(newest)
    after = tuple(values[column.key] for column in _POSITION_COLUMNS)
    return None if after == before else newest
