"""Group commit (``Pipeline.ingest_batch``, ``app.pipeline.group_commit``): a batch stores what
one-by-one ingestion stores, keeps per-badge order, and one bad message does not fail the others."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import func, select, text

from app.db.models import Badge, TrackChunk
from app.db.models import Uplink as UplinkRow
from app.pipeline.facilities import get_or_create_facility
from app.pipeline.group_commit import GroupCommit
from app.pipeline.ingest import ForeignDeviceError, IngestOutcome, IngestRequest, Pipeline
from ingest.messages import NetworkUplink
from tests.storage.helpers import ingest_all, messages, pipeline_for, stored_chunks, walk


def _batch(pipeline: Pipeline, items: list[NetworkUplink], key_facility_id: int | None = None) -> list[object]:
    return list(pipeline.ingest_batch([IngestRequest(item, key_facility_id) for item in items]))


def _statuses(results: list[object]) -> list[str]:
    return [result.status if isinstance(result, IngestOutcome) else type(result).__name__ for result in results]


def _same_track(factory: object, dev_eui: str, reference_dev_eui: str) -> bool:
    """The two badges' stored chunks (times, positions, accuracies, filter states) are equal."""
    chunks = stored_chunks(factory, dev_eui)  # type: ignore[arg-type]
    return bool(chunks) and chunks == stored_chunks(factory, reference_dev_eui)  # type: ignore[arg-type]


def _count(factory: object, table: type) -> int:
    with factory() as session:  # type: ignore[operator]
        return int(session.scalar(select(func.count()).select_from(table)))


def test_a_batch_stores_what_one_by_one_ingestion_stores(
    database_url: str, caplog: pytest.LogCaptureFixture,
) -> None:
    """Three badges, their uplinks interleaved in batches of 12 (first-seen badges created in
    bulk by the first batch): every track equals the track of the same uplinks ingested one by one,
    bit for bit, and every uplink took the batched path (no replay, no batch failed over to the
    single path: that fallback stores the same, so only its log line tells)."""
    walks = [walk(index, 200.0) for index in range(3)]
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        for index, sim in enumerate(walks):
            assert set(ingest_all(pipeline, messages(sim, f"aa0000000000000{index}"))) == {"processed"}
        streams = [messages(sim, f"bb0000000000000{index}") for index, sim in enumerate(walks)]
        interleaved = [item for round_ in zip(*streams, strict=False) for item in round_]
        outcomes = []
        caplog.clear()
        with caplog.at_level("WARNING", logger="app.pipeline.ingest"):
            for start in range(0, len(interleaved), 12):
                outcomes += _batch(pipeline, interleaved[start:start + 12])
        # The pipeline's warnings only (the fallback's and the retries'): INFO lines of other
        # loggers reach caplog too once an earlier test has configured logging.
        assert [record.getMessage() for record in caplog.records
                if record.name == "app.pipeline.ingest" and record.levelno >= logging.WARNING] == []
        assert _statuses(outcomes) == ["processed"] * len(interleaved)
        assert not any(outcome.replayed for outcome in outcomes if isinstance(outcome, IngestOutcome))
        for index in range(3):
            assert _same_track(factory, f"bb0000000000000{index}", f"aa0000000000000{index}")
        with factory() as session:
            badge = session.scalars(select(Badge).where(Badge.dev_eui == "bb00000000000002")).one()
            reference = session.scalars(select(Badge).where(Badge.dev_eui == "aa00000000000002")).one()
            assert (badge.filter_state, badge.position_lat, badge.battery_pct, badge.last_uplink_at) == (
                reference.filter_state, reference.position_lat, reference.battery_pct, reference.last_uplink_at)


def test_per_badge_order_in_a_batch_and_late_and_repeated_batch_mates(database_url: str) -> None:
    """One badge's uplinks in one batch apply in arrival order; a late one in the same batch is
    replayed into place (single path), a repeat is a duplicate: the track equals in-order ingest."""
    sim = walk(7, 150.0)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, messages(sim, "cc00000000000001"))) == {"processed"}
        items = messages(sim, "cc00000000000002")
        first = _batch(pipeline, items[:1])
        assert _statuses(first) == ["processed"]
        # In order, then one behind the batch's newest, then a repeat within the batch.
        batch = [*items[1:5], items[6], items[5], items[2], *items[7:10]]
        results = _batch(pipeline, batch)
        assert _statuses(results) == ["processed"] * 6 + ["duplicate"] + ["processed"] * 3
        late = results[5]
        assert isinstance(late, IngestOutcome) and late.replayed
        assert set(_statuses(_batch(pipeline, items[10:]))) == {"processed"}
        assert stored_chunks(factory, "cc00000000000002") == stored_chunks(factory, "cc00000000000001")
        assert _count(factory, UplinkRow) == 2 * len(items)


def test_a_bad_message_does_not_fail_its_batch_mates(database_url: str) -> None:
    """A message that fails inside the batch's transaction (a raw body the database cannot take)
    gets its own error; its batch-mates are stored all the same, and so is everything else."""
    sims = [walk(index, 60.0) for index in (3, 4)]
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        good = [messages(sim, f"dd0000000000000{index}") for index, sim in enumerate(sims)]
        bad = dataclasses.replace(messages(walk(5, 60.0), "dd00000000000009")[0], raw={"unserialisable": object()})
        batch = [good[0][0], good[1][0], bad, good[0][1], good[1][1]]
        results = _batch(pipeline, batch)
        statuses = _statuses(results)
        assert statuses[:2] + statuses[3:] == ["processed"] * 4
        assert isinstance(results[2], Exception)
        assert _count(factory, UplinkRow) == 4
        with factory() as session:
            assert session.scalars(select(Badge).where(Badge.dev_eui == "dd00000000000009")).all() == []


def test_a_key_of_another_facility_is_refused_alone(database_url: str) -> None:
    """A message whose ingest key may not feed the facility its application maps to is refused
    (403 on the webhook) and writes nothing; its batch-mates are stored."""
    with pipeline_for(database_url, BADGETRACK_APPLICATIONS="badges-app=default") as (pipeline, factory, _engine):
        items = messages(walk(1, 60.0), "ee00000000000001")
        assert _statuses(_batch(pipeline, items[:1])) == ["processed"]
        with factory() as session, session.begin():
            other = get_or_create_facility(session, "other").id
        refused = pipeline.ingest_batch([IngestRequest(items[1], other), IngestRequest(items[2]),
                                         IngestRequest(messages(walk(2, 60.0), "ee00000000000002")[0], other)])
        assert isinstance(refused[0], ForeignDeviceError) and isinstance(refused[2], ForeignDeviceError)
        assert isinstance(refused[1], IngestOutcome) and refused[1].status == "processed"
        assert _count(factory, UplinkRow) == 2
        assert _count(factory, Badge) == 1


def _ingest_concurrently(group: GroupCommit, streams: list[list[NetworkUplink]]) -> list[str]:
    """One thread per badge, each its badge's uplinks in order (one request at a time, as a
    network server delivers one device): batches mix the badges."""
    def run(stream: list[NetworkUplink]) -> list[str]:
        return [group.ingest(item).status for item in stream]

    with ThreadPoolExecutor(len(streams)) as pool:
        return [status for statuses in pool.map(run, streams) for status in statuses]


@contextlib.contextmanager
def _batch_sizes(pipeline: Pipeline) -> Iterator[list[int]]:
    """The size of every batch ``pipeline`` stores inside the block (its ``ingest_batch``
    wrapped, the real one doing the work)."""
    sizes: list[int] = []
    original = pipeline.ingest_batch

    def recording(requests: list[IngestRequest]) -> list[IngestOutcome | Exception]:
        sizes.append(len(requests))
        return original(requests)

    pipeline.ingest_batch = recording  # type: ignore[method-assign]
    try:
        yield sizes
    finally:
        pipeline.ingest_batch = original  # type: ignore[method-assign]


def test_concurrent_callers_share_batches_and_store_the_sequential_tracks(database_url: str) -> None:
    sims = [walk(20 + index, 150.0) for index in range(6)]
    with pipeline_for(database_url, BADGETRACK_GROUP_COMMIT_MS=5) as (pipeline, factory, _engine):
        for index, sim in enumerate(sims):
            assert set(ingest_all(pipeline, messages(sim, f"f100000000000{index:03d}"))) == {"processed"}
        group = GroupCommit.from_pipeline(pipeline)
        with _batch_sizes(pipeline) as sizes:
            try:
                statuses = _ingest_concurrently(group, [messages(sim, f"f200000000000{index:03d}")
                                                        for index, sim in enumerate(sims)])
            finally:
                group.close()
        assert set(statuses) == {"processed"}
        assert max(sizes) > 1, sizes  # the threads' uplinks did share transactions
        for index in range(len(sims)):
            assert _same_track(factory, f"f200000000000{index:03d}", f"f100000000000{index:03d}")


def _process_ingest(database_url: str, streams: list[list[NetworkUplink]], result: object) -> None:
    """A second ``badgetrack`` process: its own engine, pipeline and group commit."""
    with pipeline_for(database_url, BADGETRACK_GROUP_COMMIT_MS=3) as (pipeline, _factory, _engine):
        group = GroupCommit.from_pipeline(pipeline)
        try:
            result.put(sorted(_ingest_concurrently(group, streams)))  # type: ignore[attr-defined]
        finally:
            group.close()


def test_two_processes_on_overlapping_badges_do_not_deadlock(database_url: str) -> None:
    """Both processes get every uplink of the same 8 badges (each delivered twice, in different
    orders across badges): no deadlock, every uplink stored once, the sequential tracks."""
    if not database_url.startswith("postgresql"):
        pytest.skip("two processes writing at once: PostgreSQL (SQLite serialises writers anyway)")
    sims = [walk(40 + index, 150.0) for index in range(8)]
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        for index, sim in enumerate(sims):
            assert set(ingest_all(pipeline, messages(sim, f"a1000000000000{index:02d}"))) == {"processed"}
        streams = [messages(sim, f"a2000000000000{index:02d}") for index, sim in enumerate(sims)]
        context = multiprocessing.get_context("spawn")
        results = context.Queue()
        others = [context.Process(target=_process_ingest, args=(database_url, order, results))
                  for order in (streams, streams[::-1])]
        for process in others:
            process.start()
        outcomes = [results.get(timeout=300) for _ in others]
        for process in others:
            process.join(timeout=60)
            assert process.exitcode == 0
        total = sum(len(stream) for stream in streams)
        combined = sorted(outcomes[0] + outcomes[1])
        assert combined.count("processed") == total and combined.count("duplicate") == total
        assert _count(factory, UplinkRow) == 2 * total
        for index in range(len(sims)):
            assert _same_track(factory, f"a2000000000000{index:02d}", f"a1000000000000{index:02d}")
        with factory() as session:
            assert session.scalar(select(func.count()).select_from(TrackChunk)) > 0


def test_group_commit_off_is_the_single_path(database_url: str) -> None:
    with pipeline_for(database_url, BADGETRACK_GROUP_COMMIT_MAX=1) as (pipeline, factory, _engine):
        group = GroupCommit.from_pipeline(pipeline)
        assert not group.enabled
        calls: list[str] = []
        original = pipeline.ingest_batch
        pipeline.ingest_batch = lambda requests: calls.append("batch") or original(requests)  # type: ignore[method-assign]
        items = messages(walk(2, 60.0), "ab00000000000001")
        assert [group.ingest(item).status for item in items] == ["processed"] * len(items)
        assert calls == []
        group.close()


def test_small_batches_lock_their_badges_with_a_generic_plan(database_url: str) -> None:
    """PostgreSQL: the batched path's statements run their prepared generic plans. Left to the
    plan cache, the lock statement of a batch of 2 was planned anew on every execution (its
    generic plan costed for 10 badges and 1,000 ids loses to a custom plan for 2 every time):
    0.14 ms of the backend's CPU per batch (docs/storage.md)."""
    if not database_url.startswith("postgresql"):
        pytest.skip("PostgreSQL's plan cache")
    streams = [messages(walk(index, 400.0), f"cc00000000000{index:03d}") for index in range(8)]
    with pipeline_for(database_url) as (pipeline, _factory, engine):
        assert set(_statuses(_batch(pipeline, [stream[0] for stream in streams]))) == {"processed"}
        for round_ in range(1, 9):  # 32 batches of 2, on the pool's one connection
            for pair in range(0, 8, 2):
                items = [streams[pair][round_], streams[pair + 1][round_]]
                assert _statuses(_batch(pipeline, items)) == ["processed", "processed"]
        with engine.connect() as connection:
            plans = connection.execute(text(
                "SELECT generic_plans, custom_plans FROM pg_prepared_statements "
                "WHERE statement LIKE '%FOR UPDATE OF badges%' AND statement LIKE '%ANY%'")).all()
    assert len(plans) == 1
    generic, custom = plans[0]
    assert generic >= 25 and custom == 0


def _paced_batches(pipeline: Pipeline, items: list[NetworkUplink], gap_s: float) -> list[int]:
    """``items`` handed to a fresh group commit one every ``gap_s`` (open loop, on a schedule);
    the sizes of the batches it stored, after every uplink is committed."""
    group = GroupCommit.from_pipeline(pipeline)
    with _batch_sizes(pipeline) as sizes:
        try:
            futures = []
            started = time.perf_counter()
            for index, item in enumerate(items):
                time.sleep(max(0.0, started + index * gap_s - time.perf_counter()))
                futures.append(group.submit(item))
            assert {future.result(timeout=120).status for future in futures} == {"processed"}
        finally:
            group.close()
    return sizes


def test_a_moderate_steady_stream_gathers_past_the_window(database_url: str) -> None:
    """Uplinks 4 ms apart (250/s), a 1 ms window: alone it closes before the next uplink
    arrives, so batches hold what queued while the previous one was stored. With the arrival
    rate's wait (up to 40 ms here) a batch keeps gathering while uplinks keep coming: several
    times larger batches, the same tracks."""
    sims = [walk(60 + index, 200.0) for index in range(16)]
    streams = {name: [messages(sim, f"{name}{index:013x}") for index, sim in enumerate(sims)]
               for name in ("ab1", "ab2")}

    def interleaved(name: str) -> list[NetworkUplink]:
        return [item for round_ in zip(*streams[name], strict=False) for item in round_]

    sizes = {}
    for name, max_wait_ms in (("ab1", 0), ("ab2", 40)):
        with pipeline_for(database_url, BADGETRACK_GROUP_COMMIT_MS=1,
                          BADGETRACK_GROUP_COMMIT_MAX_WAIT_MS=max_wait_ms) as (pipeline, factory, _engine):
            sizes[name] = _paced_batches(pipeline, interleaved(name), 0.004)
    window_only = sum(sizes["ab1"]) / len(sizes["ab1"])
    rate_aware = sum(sizes["ab2"]) / len(sizes["ab2"])
    assert rate_aware >= 4.0 and rate_aware >= 2.0 * window_only, (window_only, rate_aware)
    for index in range(len(sims)):
        assert _same_track(factory, f"ab2{index:013x}", f"ab1{index:013x}")


def _rows(
    factory: object, table: type, badge_column: object, dev_eui: str, skip: tuple[str, ...],
) -> list[tuple[object, ...]]:
    """Every stored row of ``table`` of the badge, every column but ``skip``, in the table's key order."""
    columns = [column for column in table.__table__.columns if column.key not in skip]  # type: ignore[attr-defined]
    with factory() as session:  # type: ignore[operator]
        badge_id = session.scalars(select(Badge.id).where(Badge.dev_eui == dev_eui)).one()
        order = [column for column in table.__table__.primary_key.columns if column.key not in skip]  # type: ignore[attr-defined]
        return [tuple(row) for row in session.execute(
            select(*columns).where(badge_column == badge_id).order_by(*order, *columns[:2]))]


def test_a_batch_writes_every_column_as_one_by_one_ingestion_does(database_url: str) -> None:
    """The batch's writes (on PostgreSQL sent in one pipeline after the filter steps): every
    column of the raw rows (the raw body and radio JSON, payload, times, floats), of the chunks
    (their events JSON included) and of the badge rows equals what the single path stored for the
    same uplinks, which writes row by row through SQLAlchemy."""
    walks = [walk(20 + index, 300.0) for index in range(4)]
    length = min(len(sim.uplinks) for sim in walks)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        for index, sim in enumerate(walks):
            assert set(ingest_all(pipeline, messages(sim, f"ae0000000000000{index}")[:length])) == {"processed"}
        streams = [messages(sim, f"af0000000000000{index}")[:length] for index, sim in enumerate(walks)]
        assert set(_statuses(_batch(pipeline, [stream[0] for stream in streams]))) == {"processed"}  # creates them
        rest = [item for round_ in zip(*[stream[1:] for stream in streams], strict=True) for item in round_]
        for start in range(0, len(rest), len(streams)):  # every batch: one uplink of each badge
            assert set(_statuses(_batch(pipeline, rest[start:start + len(streams)]))) == {"processed"}
        for index in range(len(walks)):
            batched, single = f"af0000000000000{index}", f"ae0000000000000{index}"
            uplink_skip = ("id", "badge_id", "dedup_key", "raw")
            assert _rows(factory, UplinkRow, UplinkRow.badge_id, batched, uplink_skip) == \
                _rows(factory, UplinkRow, UplinkRow.badge_id, single, uplink_skip)
            chunk_skip = ("uplink_id", "badge_id")
            assert _rows(factory, TrackChunk, TrackChunk.badge_id, batched, chunk_skip) == \
                _rows(factory, TrackChunk, TrackChunk.badge_id, single, chunk_skip)
            badge_skip = ("id", "dev_eui", "first_seen_at")
            assert _rows(factory, Badge, Badge.id, batched, badge_skip) == \
                _rows(factory, Badge, Badge.id, single, badge_skip)
            with factory() as session:  # the raw bodies: the same but for the DevEUI they name
                raws = [session.scalars(select(UplinkRow.raw).join(Badge, Badge.id == UplinkRow.badge_id)
                                        .where(Badge.dev_eui == dev_eui).order_by(UplinkRow.t0)).all()
                        for dev_eui in (batched, single)]
            assert [json_text(raw).replace(batched.upper(), single.upper()).replace(batched, single)
                    for raw in raws[0]] == [json_text(raw) for raw in raws[1]]


def json_text(value: object) -> str:
    import json

    return json.dumps(value, sort_keys=True)


class _ProtocolTrace:
    """libpq's trace of the messages one pooled psycopg connection sends (``PGconn.trace``)."""

    def __init__(self, engine: object, path: str) -> None:
        self._file = open(path, "w")  # noqa: SIM115 - closed by close()
        self.path = path

        def trace(dbapi_connection: object, _record: object, _proxy: object) -> None:
            pgconn = dbapi_connection.pgconn  # type: ignore[attr-defined]
            pgconn.trace(self._file.fileno())
            from psycopg.pq import Trace

            pgconn.set_trace_flags(Trace.SUPPRESS_TIMESTAMPS | Trace.REGRESS_MODE)

        from sqlalchemy import event

        event.listen(engine, "checkout", trace)

    def sent(self) -> list[str]:
        """The names of the messages sent so far (``F`` lines), in order."""
        self._file.flush()
        with open(self.path) as lines:
            return [line.rstrip("\n").split("\t")[2].split(" ")[0] for line in lines if line.startswith("F\t")]

    def close(self) -> None:
        self._file.close()


def test_a_steady_batch_is_five_round_trips(database_url: str, tmp_path: object) -> None:
    """PostgreSQL: a steady batch of 8 uplinks (8 badges) sends the pool's pre-ping, BEGIN (psycopg
    syncs after it), the SET LOCAL and the lock in one pipeline, then the raw rows, the chunks and
    the badge rows in one pipeline, then COMMIT: 5 waits for the server (a Query or a Sync each),
    where the SET and the lock had one each and each of the three writes a pipeline (and a Sync) of
    its own (8)."""
    if not database_url.startswith("postgresql"):
        pytest.skip("psycopg's pipeline mode")
    streams = [messages(walk(index, 200.0), f"ad00000000000{index:03d}") for index in range(8)]
    with pipeline_for(database_url) as (pipeline, _factory, engine):
        assert set(_statuses(_batch(pipeline, [stream[0] for stream in streams]))) == {"processed"}
        trace = _ProtocolTrace(engine, f"{tmp_path}/trace.txt")
        try:
            engine.pool.dispose()  # the next checkout connects anew, traced; the first batch below warms it
            assert set(_statuses(_batch(pipeline, [stream[1] for stream in streams]))) == {"processed"}
            before = len(trace.sent())
            assert set(_statuses(_batch(pipeline, [stream[2] for stream in streams]))) == {"processed"}
            sent = trace.sent()[before:]
        finally:
            trace.close()
    waits = [message for message in sent if message in ("Query", "Sync")]
    assert len(waits) == 5, "\n".join(sent)
    assert sent.count("Execute") == 3 + 3 * len(streams), sent  # BEGIN, SET, lock; a row of each write per uplink
