"""Group commit and a database outage: the connection of a batch's transaction is reset while the
batch waits for a badge lock; every webhook request of the batch is answered 503 (never 2xx, never
500) and nothing of the batch is stored, not even the uplinks of the badges it had locked."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime

import httpx
from sqlalchemy import func, select, text

from app.api.app import create_app
from app.db.engine import make_engine
from app.db.models import Badge, TrackChunk
from app.db.models import Uplink as UplinkRow
from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import make_settings
from tests.live_server import live_server
from tests.ops.outage import PRODUCTION_PROBE, proxied_postgres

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
