"""PostgreSQL stalled for 10 s and then restarted under webhook load: 503 with Retry-After within
a second (never a 500, never a hang), /readyz 503 meanwhile, and recovery without intervention;
every 2xx answer is in the archive, once."""

from __future__ import annotations

import time
from collections.abc import Callable

import httpx

from app.api.app import create_app
from tests.e2e.conftest import make_settings
from tests.live_server import live_server
from tests.ops.load import Answer, WebhookLoad
from tests.ops.outage import PRODUCTION_PROBE, proxied_postgres, stored_frames

STALL_S = 10.0
CUT_S = 3.0
# The 503 of a stalled database: the ingest deadline (0.4 s) plus the stall window (0.4 s), and
# /readyz's own 0.8 s: 0.80-0.81 s measured on a quiet machine. Since the verdict also waits for the
# pool to have had no answer for the window (a busy server is not a stalled database,
# app/api/readiness.py), the suite's load took it to 1.07 and 1.10 s in two fresh-clone CI runs
# (session 10). 1.5 s still fails a hang or a probe that waits on the stalled pool, and it is far
# inside the 5 s after which The Things Stack and ChirpStack give up on the webhook
# (docs/operations.md "Database outages").
ANSWER_WITHIN_S = 1.5


def _until(condition: Callable[[], bool], timeout_s: float, what: str) -> float:
    started = time.monotonic()
    while not condition():
        assert time.monotonic() - started < timeout_s, what
        time.sleep(0.1)
    return time.monotonic() - started


def test_stall_and_restart_under_load_answer_503_and_recover() -> None:
    with proxied_postgres() as database:
        settings = make_settings(database.proxied_url, BADGETRACK_OFFLINE_CHECK_INTERVAL_S=1, **PRODUCTION_PROBE)
        app = create_app(settings)
        assert settings.ingest_token
        with live_server(app) as base_url:
            def ready() -> int:
                return httpx.get(f"{base_url}/readyz", timeout=10).status_code

            assert ready() == 200
            load = WebhookLoad(base_url, settings.ingest_token, threads=4).start()
            _until(lambda: load.count(200) >= 20, 30, "no load before the outage")

            database.proxy.stall()  # SIGSTOP, as the clients see it
            stalled_at = time.monotonic()
            time.sleep(1.5)
            probe_started = time.monotonic()
            assert ready() == 503
            readyz_s = time.monotonic() - probe_started
            time.sleep(max(0.0, STALL_S - (time.monotonic() - stalled_at)))
            during_stall = load.count(503)
            database.proxy.resume()
            ok_before = load.count(200)
            recovered_stall_s = _until(lambda: load.count(200) > ok_before + 8 and ready() == 200, 30,
                                       "no recovery after the stall")

            database.proxy.cut()  # a restart: every connection reset, new ones refused
            time.sleep(0.5)
            assert ready() == 503
            time.sleep(CUT_S)
            database.proxy.start()
            ok_before = load.count(200)
            recovered_cut_s = _until(lambda: load.count(200) > ok_before + 8 and ready() == 200, 30,
                                     "no recovery after the restart")
            answers = load.stop()
        app.state.engine.dispose()
        stored = stored_frames(database.url)

    statuses = {answer.status for answer in answers}
    assert statuses <= {200, 503}, [a for a in answers if a.status not in (200, 503)][:5]
    refused: list[Answer] = [answer for answer in answers if answer.status == 503]
    assert during_stall >= 8 and len(refused) > during_stall, len(refused)
    assert all(answer.retry_after for answer in refused)
    slowest_503_s = max(answer.elapsed_s for answer in refused)
    assert slowest_503_s < ANSWER_WITHIN_S, slowest_503_s
    assert readyz_s < ANSWER_WITHIN_S
    accepted = [(answer.dev_eui, answer.f_cnt) for answer in answers if answer.status == 200]
    missing = [frame for frame in accepted if stored.get(frame) != 1]
    assert missing == [], missing[:5]
    print(f"\nwebhook outage: {len(answers)} requests, {len(accepted)} x 200, {len(refused)} x 503 "
          f"(slowest 503 {slowest_503_s:.2f} s), /readyz 503 in {readyz_s:.2f} s; recovered "
          f"{recovered_stall_s:.1f} s after the stall, {recovered_cut_s:.1f} s after the restart")
