"""A busy server is not a stalled database: webhooks past their ingest deadline while the database
answers, slowly but surely, are answered 2xx after their commit, not 503 "database not answering"
(issue 11's soak: a CPU-saturated server told the network server its database was unusable while
storing its uplinks). The stalled database's 503 in time: tests/ops/test_webhook_outage.py."""

from __future__ import annotations

import time

import httpx

from app.api.app import create_app
from tests.e2e.conftest import make_settings
from tests.live_server import live_server
from tests.ops.load import WebhookLoad
from tests.ops.outage import PRODUCTION_PROBE, proxied_postgres, stored_frames

# Every answer of the database 0.25 s late: a batch's round trips (pre-ping, BEGIN, lock,
# inserts, updates, COMMIT) take it past the 0.4 s deadline, while one query answers within the
# 0.4 s probe time; through the pool, the probe's pre-ping and query took 0.5 s.
ANSWER_DELAY_S = 0.25
SLOW_S = 8.0


def test_a_slow_but_answering_database_gets_late_2xx_not_503() -> None:
    with proxied_postgres() as database:
        settings = make_settings(database.proxied_url, **PRODUCTION_PROBE)
        app = create_app(settings)
        assert settings.ingest_token
        with live_server(app) as base_url:
            assert httpx.get(f"{base_url}/readyz", timeout=10).status_code == 200
            load = WebhookLoad(base_url, settings.ingest_token, threads=4).start()
            started = time.monotonic()
            while load.count(200) < 20:
                assert time.monotonic() - started < 30, "no load before the slow database"
                time.sleep(0.1)
            database.proxy.slow(ANSWER_DELAY_S)
            slow_from = time.monotonic()
            time.sleep(SLOW_S)
            database.proxy.slow(0.0)
            slow_until = time.monotonic()
            time.sleep(1.0)
            answers = load.stop()
        app.state.engine.dispose()
        stored = stored_frames(database.url)

    during = [answer for answer in answers if slow_from <= answer.sent_at < slow_until - 2.0]
    late = [answer for answer in during if answer.elapsed_s > settings.ingest_deadline_s]
    assert len(late) >= 8, [round(answer.elapsed_s, 2) for answer in during]  # past the deadline indeed
    assert {answer.status for answer in answers} == {200}, \
        sorted((answer.status, round(answer.elapsed_s, 2)) for answer in answers if answer.status != 200)[:10]
    missing = [(a.dev_eui, a.f_cnt) for a in answers if stored.get((a.dev_eui, a.f_cnt)) != 1]
    assert missing == [], missing[:5]
    print(f"\nslow database: {len(during)} requests while answers were {ANSWER_DELAY_S} s late, "
          f"{len(late)} past the {settings.ingest_deadline_s} s deadline, all 200 (slowest "
          f"{max(answer.elapsed_s for answer in during):.2f} s)")
