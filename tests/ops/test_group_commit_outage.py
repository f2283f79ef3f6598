"""Group commit and a database outage: the connection of a batch's transaction is reset while the
batch waits for a badge lock; every webhook request of the batch is answered 503 (never 2xx, never
500) and nothing of the batch is stored, not even the uplinks of the badges it had locked. And an
outage that outlasts several batches (each retried, each failing to reconnect): every failure is a
database-unavailable error, and once the database is back every batch stores, first time."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime

import httpx
from sqlalchemy import func, select, text
from sqlalchemy.exc import OperationalError

from app.api.app import create_app
from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge, TrackChunk
from app.db.models import Uplink as UplinkRow
from app.pipeline.group_commit import GroupCommit
from app.pipeline.ingest import IngestOutcome, Pipeline
from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import make_settings
from tests.live_server import live_server
from tests.ops.outage import PRODUCTION_PROBE, proxied_postgres
from tests.storage.helpers import make_settings as pipeline_settings
from tests.storage.helpers import messages, walk

BADGES = [f"0e00000000000{index:03d}" for index in range(6)]


def _body(dev_eui: str, f_cnt: int, t0: int) -> dict[str, object]:
    uplink = Uplink(t0=t0 + 30 * f_cnt, segments=(Segment(10, 30.0, 7.0, 2.0),))
    return ttn_uplink_body(dev_eui=dev_eui, f_cnt=f_cnt, payload=encode_uplink(uplink), received_at=datetime.now(UTC))


def test_an_outage_mid_batch_answers_503_to_every_caller_and_stores_nothing() -> None:
    with proxied_postgres() as database:
        # A long window and one committer, so that the concurrent requests below form ONE batch
        # (several committers each gather their own: 1 run in 10 stored one badge's batch apart),
        # sent through one client: an httpx client per request builds an SSL context each, ~35 ms
        # of CPU under the GIL, and six of them on a loaded CI machine spread the requests over
        # more than a 300 ms window (CI, 2026-12-18: three badges committed in a batch of their own).
        settings = make_settings(database.proxied_url, BADGETRACK_GROUP_COMMIT_MS=1000,
                                 BADGETRACK_GROUP_COMMIT_WORKERS=1, BADGETRACK_OFFLINE_CHECK_INTERVAL_S=0,
                                 **PRODUCTION_PROBE)
        app = create_app(settings)
        headers = {"Authorization": f"Bearer {settings.ingest_token}"}
        t0 = int(time.time()) - 3600
        direct = make_engine(database.url)
        with live_server(app) as base_url:
            url = f"{base_url}/api/v1/ingest/ttn"
            for dev_eui in BADGES:
                assert httpx.post(url, json=_body(dev_eui, 1, t0), headers=headers, timeout=30).status_code == 200
            with direct.connect() as blocker:
                blocker.execute(select(Badge.id).where(Badge.dev_eui == BADGES[3]).with_for_update())
                limits = httpx.Limits(max_connections=len(BADGES))
                with ThreadPoolExecutor(len(BADGES)) as pool, \
                        httpx.Client(headers=headers, timeout=30, limits=limits) as client:
                    answers = [pool.submit(client.post, url, json=_body(dev_eui, 2, t0)) for dev_eui in BADGES]
                    deadline = time.monotonic() + 20
                    with direct.connect() as watcher:
                        while not watcher.execute(text(
                                "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() "
                                "AND wait_event_type = 'Lock'")).scalar_one():
                            assert time.monotonic() < deadline, "the batch never waited for the locked badge"
                            time.sleep(0.05)
                    database.proxy.cut()  # the batch's connection is reset, new ones are refused
                    statuses = [answer.result().status_code for answer in answers]
                blocker.rollback()
        with direct.connect() as check:
            stored = check.execute(select(func.count()).select_from(UplinkRow)).scalar_one()
            chunks = check.execute(select(func.count()).select_from(TrackChunk)).scalar_one()
            newest = check.execute(select(func.max(Badge.filter_t0))).scalar_one()
        direct.dispose()
        assert statuses == [503] * len(BADGES)
        assert stored == len(BADGES)  # the first uplinks only
        assert chunks == len(BADGES)
        assert newest == t0 + 30


def test_an_outage_over_several_batches_fails_each_as_unavailable_and_every_batch_after_it_stores() -> None:
    """Two committers, three badges: a round stored, then the database cut for three rounds (each
    batch fails, its retry cannot connect either), then back. Every failure is an OperationalError
    (what the MQTT ingester retries and the webhook answers 503 to: anything else would be
    acknowledged as a poison message or answered 500), and after the outage every round, the
    failed ones resubmitted first as a network server or broker redelivers them, is stored at the
    first attempt, each uplink once."""
    streams = [messages(walk(index, 120.0), f"0f0000000000000{index}") for index in range(3)]
    rounds = 8
    with proxied_postgres() as database:
        engine = make_engine(database.proxied_url)
        pipeline = Pipeline(make_session_factory(engine), pipeline_settings(database.proxied_url))
        group = GroupCommit(pipeline, window_ms=20, max_batch=16, workers=2)

        def round_(number: int) -> list[IngestOutcome | BaseException]:
            futures = [group.submit(stream[number]) for stream in streams]
            return [future.exception(timeout=60) or future.result() for future in futures]

        try:
            assert [outcome.status for outcome in round_(0) if isinstance(outcome, IngestOutcome)] == ["processed"] * 3
            database.proxy.cut()
            down = [result for number in (1, 1, 1) for result in round_(number)]  # the same uplinks, redelivered
            database.proxy.start()
            after = [round_(number) for number in range(1, rounds)]
        finally:
            group.close()
            engine.dispose()
        stored = stored_frames_by_badge(database.url)
    assert [type(result).__name__ for result in down] == ["OperationalError"] * 9
    assert all(isinstance(result, OperationalError) for result in down)
    assert [[getattr(result, "status", repr(result)) for result in results] for results in after] == \
        [["processed"] * 3] * (rounds - 1)
    assert stored == {stream[0].dev_eui: rounds for stream in streams}


def stored_frames_by_badge(database_url: str) -> dict[str, int]:
    engine = make_engine(database_url)
    try:
        with engine.connect() as connection:
            rows = connection.execute(select(Badge.dev_eui, func.count(UplinkRow.id))
                                      .join(UplinkRow, UplinkRow.badge_id == Badge.id).group_by(Badge.dev_eui))
            return {dev_eui: int(count) for dev_eui, count in rows}
    finally:
        engine.dispose()
