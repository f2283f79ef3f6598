"""SIGTERM under webhook load: ``badgetrack serve`` answers /readyz 503 for the drain time while
it goes on serving (the load balancer, polling /readyz, routes the load away), then stops
accepting, finishes what is in flight and exits 0 in bounded time; every 2xx answer is stored and
no request gets a reset."""

from __future__ import annotations

import secrets
import signal
import time

import httpx

from app.cli.main import GRACEFUL_SHUTDOWN_S
from tests.e2e.conftest import badgetrack_cli
from tests.live_server import free_port
from tests.ops.cli import REPO, cli_env
from tests.ops.load import WebhookLoad
from tests.ops.outage import stored_frames

DRAIN_S = 2.0


def test_sigterm_under_load_loses_no_acknowledged_uplink(database_url: str) -> None:
    port = free_port()
    ingest = f"ingest-{secrets.token_hex(8)}"
    env = cli_env(DATABASE_URL=database_url, BADGETRACK_INGEST_TOKEN=ingest, BADGETRACK_SHUTDOWN_DRAIN_S=str(DRAIN_S))
    with badgetrack_cli(["serve", "--port", str(port)], cwd=REPO, env=env) as run:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/readyz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert run.process.poll() is None and time.monotonic() < deadline, run.stderr
            time.sleep(0.1)
        load = WebhookLoad(base, ingest, threads=4, fresh_connections=True).start()
        while load.count(200) < 40:
            assert time.monotonic() < deadline, run.stderr
            time.sleep(0.05)
        run.process.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        while httpx.get(f"{base}/readyz", timeout=5).status_code == 200:  # the load balancer's health check
            assert time.monotonic() - signalled < DRAIN_S, "not draining"
            time.sleep(0.1)
        load.route_away()
        served_while_draining = load.count(200)
        run.process.wait(timeout=DRAIN_S + GRACEFUL_SHUTDOWN_S + 20)
        exit_s = time.monotonic() - signalled
        answers = load.stop()
    assert run.process.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    # Bounded by the graceful timeout plus the interpreter's own exit (its final garbage
    # collections take seconds on this shared machine, after "Application shutdown complete").
    assert exit_s < DRAIN_S + GRACEFUL_SHUTDOWN_S + 20
    assert [answer for answer in answers if answer.status != 200] == []  # no reset, no refusal, no 5xx
    stored = stored_frames(database_url)
    accepted = [(answer.dev_eui, answer.f_cnt) for answer in answers if answer.status == 200]
    assert [frame for frame in accepted if stored.get(frame) != 1] == []
    print(f"\nSIGTERM under load: {len(accepted)} x 200 all stored ({served_while_draining} by the time the "
          f"drain was seen), none refused or reset, exit 0 in {exit_s:.1f} s")
