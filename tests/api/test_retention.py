"""Retention: data older than each facility's retention_days goes, newer data stays.

Old data is ingested through the real pipeline with an old t0 and a matching reception time
(the pipeline rejects a t0 far from reception), on both backends; on PostgreSQL the old day
partitions are dropped whole.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import NamedTuple

import httpx
import pytest
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.api.app import create_app
from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge, Facility, TrackChunk, Uplink
from app.pipeline.facilities import ensure_default_facility
from app.pipeline.ingest import Pipeline
from app.settings import Settings
from app.tracks.retention import RetentionJob, purge_expired
from tests.api.conftest import OPERATOR_TOKEN, ORIGIN_A, make_settings, simulated_messages
from tests.live_server import live_server

DAY_S = 86400


class IngestSetup(NamedTuple):
    settings: Settings
    session_factory: sessionmaker[Session]
    pipeline: Pipeline


@pytest.fixture
def ingest_setup(database_url: str) -> Iterator[IngestSetup]:
    """A pipeline on the migrated database, with the default facility the walks are ingested into."""
    settings = make_settings(database_url)
    engine = make_engine(database_url)
    session_factory = make_session_factory(engine)
    with session_factory() as session:
        ensure_default_facility(session, settings)
        session.commit()
    try:
        yield IngestSetup(settings, session_factory, Pipeline(session_factory, settings))
    finally:
        engine.dispose()


def _counts(session_factory: sessionmaker[Session], dev_eui: str) -> tuple[int, int]:
    with session_factory() as session:
        badge_id = session.scalars(select(Badge.id).where(Badge.dev_eui == dev_eui)).one()
        uplinks = session.scalar(select(func.count()).select_from(Uplink).where(Uplink.badge_id == badge_id))
        chunks = session.scalar(select(func.count()).select_from(TrackChunk).where(TrackChunk.badge_id == badge_id))
    return int(uplinks or 0), int(chunks or 0)


def _ingest_walk(pipeline: Pipeline, dev_eui: str, application: str, start_s: int, seed: int) -> int:
    messages = simulated_messages(dev_eui, application, ORIGIN_A, seed=seed, start_time_s=start_s, duration_s=600.0)
    for message in messages:
        assert pipeline.ingest(message).status == "processed"
    return len(messages)


def test_purge_deletes_old_and_keeps_new_per_facility(database_url: str) -> None:
    settings = make_settings(database_url)
    app = create_app(settings)  # startup (default facility, keys) runs in live_server below
    session_factory = app.state.session_factory
    now = datetime.now(UTC)
    now_s = int(now.timestamp())
    with live_server(app) as base_url:
        operator = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"})
        long_keep = operator.post("/api/v1/facilities", json={
            "name": "keeps-a-year", "origin": {"lat": ORIGIN_A[0], "lon": ORIGIN_A[1]},
            "retention_days": 365, "applications": ["app-long"],
        })
        assert long_keep.status_code == 201
        pipeline = app.state.pipeline
        old_start = now_s - 100 * DAY_S  # past the default facility's 90 days
        _ingest_walk(pipeline, "c0000000000000c1", "app-default", old_start, seed=21)
        _ingest_walk(pipeline, "c0000000000000c2", "app-default", now_s - 3 * 3600, seed=22)
        _ingest_walk(pipeline, "c0000000000000c3", "app-long", old_start, seed=23)
        with session_factory() as session:  # the old badge's latest position is old too
            assert session.scalar(select(Badge.position_time).where(Badge.dev_eui == "c0000000000000c1")) is not None
        old_before, new_before, long_before = (_counts(session_factory, d) for d in
                                               ("c0000000000000c1", "c0000000000000c2", "c0000000000000c3"))
        assert min(old_before + new_before + long_before) > 0

        report = purge_expired(session_factory, settings, batch_rows=7)  # tiny batches: many transactions

        assert _counts(session_factory, "c0000000000000c1") == (0, 0)
        assert _counts(session_factory, "c0000000000000c2") == new_before
        assert _counts(session_factory, "c0000000000000c3") == long_before  # 365-day facility keeps it
        with session_factory() as session:
            assert session.scalar(select(Badge.position_lat).where(Badge.dev_eui == "c0000000000000c1")) is None
            assert session.scalar(select(Badge.position_lat).where(Badge.dev_eui == "c0000000000000c2")) is not None
        if session_factory.kw["bind"].dialect.name == "postgresql":
            # The 365-day facility holds the old day, so no partition of it may be dropped.
            assert report.partitions_dropped == []
        assert report.uplinks + report.track_chunks >= sum(old_before)

        # Through the API: the old range is empty, the new one is not.
        start = datetime.fromtimestamp(old_start - 60, UTC)
        old = operator.get("/api/v1/badges/c0000000000000c1/track",
                           params={"start": start.isoformat(), "end": (start + timedelta(hours=1)).isoformat()})
        assert old.status_code == 200 and old.json()["features"] == []
        assert operator.get("/api/v1/badges/c0000000000000c2/track").json()["features"]

        # Once no facility keeps that old day, PostgreSQL drops its partitions whole.
        with session_factory() as session:
            session.execute(update(Facility).values(retention_days=30))
            session.commit()
        report = purge_expired(session_factory, settings)
        assert _counts(session_factory, "c0000000000000c3") == (0, 0)
        if session_factory.kw["bind"].dialect.name == "postgresql":
            old_day = datetime.fromtimestamp(old_start, UTC).strftime("%Y%m%d")
            assert f"uplinks_p{old_day}" in report.partitions_dropped
            assert f"track_chunks_p{old_day}" in report.partitions_dropped
        assert _counts(session_factory, "c0000000000000c2") == new_before
        operator.close()


def test_retention_job_runs_periodically_and_stops(ingest_setup: IngestSetup) -> None:
    settings, session_factory, pipeline = ingest_setup
    now_s = int(time.time())
    _ingest_walk(pipeline, "d0000000000000d1", "app-x", now_s - 95 * DAY_S, seed=31)
    job = RetentionJob(session_factory, settings, interval_s=0.2, first_delay_s=0.0)
    job.start()
    try:
        deadline = time.monotonic() + 20
        while job.runs < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        job.stop()
    assert job.runs >= 2
    assert _counts(session_factory, "d0000000000000d1") == (0, 0)
    runs = job.runs
    time.sleep(0.5)
    assert job.runs == runs  # stopped


def test_purge_runs_alongside_ingestion(ingest_setup: IngestSetup) -> None:
    """Small batches interleave with the ingest writer: neither fails (no SQLITE_BUSY, no deadlock)."""
    settings, session_factory, pipeline = ingest_setup
    now_s = int(time.time())
    for index in range(3):
        _ingest_walk(pipeline, f"e00000000000000{index}", "app-x", now_s - 120 * DAY_S + index * 3600, seed=50 + index)
    errors: list[BaseException] = []
    reports = []

    def purge() -> None:
        try:
            reports.append(purge_expired(session_factory, settings, batch_rows=3))
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    worker = threading.Thread(target=purge)
    worker.start()
    fresh = simulated_messages(
        "e0000000000000ff", "app-x", ORIGIN_A, seed=59, start_time_s=now_s - 3600, duration_s=600.0
    )
    statuses = [pipeline.ingest(message).status for message in fresh]
    worker.join(timeout=120)
    assert not worker.is_alive() and errors == []
    assert set(statuses) == {"processed"}
    # SQLite deletes rows in batches; PostgreSQL drops the old day's partitions (DROP takes a
    # lock on the parent table that the concurrent ingest waits out).
    assert reports[0].uplinks > 0 or reports[0].partitions_dropped
    for index in range(3):
        assert _counts(session_factory, f"e00000000000000{index}") == (0, 0)
    assert _counts(session_factory, "e0000000000000ff")[0] == len(fresh)
