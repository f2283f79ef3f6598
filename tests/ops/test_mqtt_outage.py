"""The MQTT path loses nothing: 500 uplinks published while ``badgetrack mqtt`` is stopped (and
stopped again by SIGTERM while it works through them) and 500 while PostgreSQL is unreachable are
all stored, each exactly once, by the real command against the real broker (persistent session,
QoS 1, acknowledgement after the commit). Every one is processed (badge times in the past, in
order), and the metrics port of the process that ended the test counts exactly what it did."""

from __future__ import annotations

import json
import re
import secrets
import signal
import time
from collections.abc import Callable
from datetime import UTC, datetime

import httpx

from fusion.uplink import Segment, Uplink
from ingest.chirpstack import chirpstack_up_body
from ingest.codec import encode_uplink
from tests.e2e.conftest import CliRun, badgetrack_cli
from tests.live_server import free_port
from tests.mqtt.broker import broker_options, forget_session, publish, unique
from tests.ops.cli import REPO, cli_env
from tests.ops.outage import proxied_postgres, stored_frames, stored_statuses
from tests.ops.test_health import sample

BADGES = 10
PER_PHASE = 500
FRAMES_PER_BADGE = PER_PHASE // BADGES


def _messages(application_id: str, badges: list[str], first_f_cnt: int) -> list[tuple[str, bytes]]:
    """``PER_PHASE`` uplinks, 30 s of badge time apart per badge from ``first_f_cnt``: both phases
    lie hours in the past (well inside the replay window, never past the future tolerance, which
    would archive them as ``decode_error`` instead of processing them)."""
    t0 = int(time.time()) - 5 * 3600
    messages = []
    for n in range(PER_PHASE // len(badges)):
        f_cnt = first_f_cnt + n
        for dev_eui in badges:
            uplink = Uplink(t0=t0 + 30 * f_cnt, segments=(Segment(10, 30.0, 7.0, 2.0),))
            body = chirpstack_up_body(dev_eui=dev_eui, f_cnt=f_cnt, payload=encode_uplink(uplink),
                                      received_at=datetime.now(UTC), application_id=application_id)
            messages.append((f"application/{application_id}/device/{dev_eui}/event/up", json.dumps(body).encode()))
    return messages


def _until(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.2)


def _wait_subscribed(run: CliRun, times: int = 1) -> None:
    _until(lambda: run.stderr.count('msg="mqtt subscribed"') >= times or run.process.poll() is not None, 30,
           "badgetrack mqtt did not subscribe")
    assert run.process.poll() is None, run.stderr


def _stop(run: CliRun) -> None:
    run.process.send_signal(signal.SIGTERM)
    run.process.wait(timeout=30)
    assert run.process.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr, run.stderr


def test_nothing_is_lost_while_the_ingester_is_stopped_or_the_database_is_down() -> None:
    options = broker_options(client_id=unique("bt-outage"))
    application_id = unique("app")
    badges = [secrets.token_hex(8) for _ in range(BADGES)]
    metrics_port = free_port()
    with proxied_postgres() as database:
        env = cli_env(DATABASE_URL=database.proxied_url, BADGETRACK_LOG_LEVEL="INFO")
        command = ["mqtt", "--url", f"mqtt://{options.host}:{options.port}", "--client-id", options.client_id,
                   "--topic", f"application/{application_id}/device/+/event/+",
                   "--metrics-port", str(metrics_port)]
        try:
            with badgetrack_cli(command, cwd=REPO, env=env) as run:  # creates the persistent session
                _wait_subscribed(run)
                _stop(run)
            publish(options, _messages(application_id, badges, first_f_cnt=1))  # queued by the broker

            with badgetrack_cli(command, cwd=REPO, env=env) as run:  # SIGTERM while it works through them
                _until(lambda: len(stored_frames(database.url)) >= PER_PHASE // 10 or run.process.poll() is not None,
                       120, "the uplinks queued while stopped did not arrive")
                _stop(run)
            stored_before_restart = len(stored_frames(database.url))

            with badgetrack_cli(command, cwd=REPO, env=env) as run:
                _until(lambda: len(stored_frames(database.url)) == PER_PHASE or run.process.poll() is not None,
                       120, "the uplinks queued while stopped did not all arrive")
                _wait_subscribed(run)  # running (the previous one may have stored them all): now the outage
                database.proxy.cut()
                publish(options, _messages(application_id, badges, first_f_cnt=1 + FRAMES_PER_BADGE))
                time.sleep(3.0)  # retried with backoff, unacknowledged
                assert len(stored_frames(database.url)) == PER_PHASE
                database.proxy.start()
                _until(lambda: len(stored_frames(database.url)) == 2 * PER_PHASE or run.process.poll() is not None,
                       180, "the uplinks published during the outage did not all arrive")
                scraped = httpx.get(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10).text
                _stop(run)
            stored = stored_frames(database.url)
            statuses = stored_statuses(database.url)
        finally:
            forget_session(options)

    assert len(stored) == 2 * PER_PHASE
    assert set(stored.values()) == {1}  # each once (a redelivery is recognised as a duplicate)
    assert {dev_eui for dev_eui, _ in stored} == set(badges)
    assert stored_before_restart <= PER_PHASE
    assert statuses == {"processed": 2 * PER_PHASE}
    # The last process's metrics port: it processed all that the one stopped by SIGTERM had not,
    # the outage's uplinks included (committed on a retry), and saw as duplicates what it was
    # redelivered of the earlier session (committed there, not yet acknowledged).
    def uplinks_counted(outcome: str) -> float:
        return sample(scraped, "badgetrack_uplinks_total", network="chirpstack", outcome=outcome)

    print(f"\nrun 2 stored {stored_before_restart}; run 3 counted {uplinks_counted('processed')} processed, "
          f"{uplinks_counted('duplicate')} duplicate")
    assert uplinks_counted("processed") == 2 * PER_PHASE - stored_before_restart
    committed = re.findall(r'msg="mqtt stopped".* processed=(\d+)', run.stderr)  # any outcome, by this process
    assert len(committed) == 1, run.stderr
    assert uplinks_counted("duplicate") == int(committed[0]) - uplinks_counted("processed")
    assert [outcome for outcome in ("late", "decode_error", "ignored") if uplinks_counted(outcome)] == []
    assert "database unavailable, retrying" in run.stderr
