"""First-seen badges under concurrency (issue 11's soak: a batch inserting a first-seen badge lost a
``lock timeout`` and was then ingested one by one).

The cause, in two parts: the partition DDL's ``SET lock_timeout = '5s'`` stayed on the pooled
connection it ran on, so every later ingest transaction on that connection gave up on a lock after
5 s; and a batch created its first-seen badges inside its own transaction, after locking the
batch's known badges, so a second batch with the same new badge (its next uplink, sent by a client
that gave up on the first, or by a network server delivering concurrently) waited for the whole
first batch, holding its own locks meanwhile."""

from __future__ import annotations

import logging
import threading
import time
from datetime import date

import pytest
from sqlalchemy import text

from app.db import partitions
from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge
from app.pipeline.facilities import ensure_default_facility
from app.pipeline.ingest import IngestOutcome, IngestRequest
from tests.storage.helpers import make_settings, messages, pipeline_for, walk


def _postgres_only(database_url: str) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("lock waits between transactions: PostgreSQL (SQLite has one writer)")


def test_partition_ddl_leaves_no_lock_timeout_on_pooled_connections(database_url: str) -> None:
    """The DDL bounds its own lock wait only: the connection it ran on goes back to the pool with
    the server's lock_timeout (0: wait), which an ingest transaction then runs with."""
    _postgres_only(database_url)
    with pipeline_for(database_url) as (_pipeline, _factory, engine):
        partitions.ensure_days(engine, {date(2031, 1, 7)})
        partitions.drop_partitions_before(engine, date(2031, 1, 8))
        with engine.connect() as connection:
            assert connection.execute(text("SHOW lock_timeout")).scalar() == "0"


def test_a_batch_with_a_badge_another_transaction_is_creating_waits_and_stays_batched(
    database_url: str, caplog: pytest.LogCaptureFixture,
) -> None:
    """Another transaction has inserted first-seen badge A and holds it for 6 s (a slow concurrent
    ingest of A's previous uplink). A batch of A's next uplink and two other first-seen badges'
    first uplinks waits for it, without a lock timeout, and is stored as one batch: nothing goes
    one by one, every uplink is processed."""
    _postgres_only(database_url)
    items = {dev_eui: messages(walk(index, 60.0), dev_eui)
             for index, dev_eui in enumerate(("ab00000000000001", "ab00000000000002", "ab00000000000003"))}
    with pipeline_for(database_url) as (pipeline, _factory, _engine):
        # The first uplink of the day creates its partitions (on a pooled connection).
        assert pipeline.ingest(messages(walk(9, 60.0), "ab00000000000009")[0]).status == "processed"
        held = threading.Event()

        def hold_badge_a() -> None:  # another process: its own engine
            other = make_engine(database_url)
            with make_session_factory(other)() as session, session.begin():
                facility = ensure_default_facility(session, make_settings(database_url))
                session.add(Badge(dev_eui="ab00000000000001", facility_id=facility.id, active=True, network="ttn",
                                  application_id="badges-app", first_seen_at=items["ab00000000000001"][0].received_at))
                session.flush()
                held.set()
                time.sleep(6.0)
                session.rollback()  # it failed after all: the batch creates A itself
            other.dispose()

        holder = threading.Thread(target=hold_badge_a)
        holder.start()
        assert held.wait(10)
        batch = [IngestRequest(items["ab00000000000001"][1]), IngestRequest(items["ab00000000000002"][0]),
                 IngestRequest(items["ab00000000000003"][0])]
        caplog.clear()
        with caplog.at_level("WARNING", logger="app.pipeline.ingest"):
            results = pipeline.ingest_batch(batch)
        holder.join()
    warnings = [record.getMessage() + " " + str(getattr(record, "error", "")) for record in caplog.records
                if record.name == "app.pipeline.ingest" and record.levelno >= logging.WARNING]
    assert warnings == []
    assert [result.status if isinstance(result, IngestOutcome) else repr(result) for result in results] == \
        ["processed"] * 3
    assert not any(isinstance(result, IngestOutcome) and result.replayed for result in results)
