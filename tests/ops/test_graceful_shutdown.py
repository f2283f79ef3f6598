"""SIGTERM under webhook load: ``badgetrack serve`` answers /readyz 503 for the drain time while
it goes on serving (the load balancer, polling /readyz, routes the load away), then stops
accepting, finishes what is in flight and exits 0 in bounded time; every 2xx answer is stored and
no request gets a reset. With ``--workers 2`` every worker drains so (app/cli/supervisor.py),
whether SIGTERM reaches the parent only (docker stop, Kubernetes) or every process of the service
at once (systemd's default control-group kill), where each worker gets it twice."""

from __future__ import annotations

import os
import re
import secrets
import signal
import time

import httpx
import pytest

from app.cli.server import GRACEFUL_SHUTDOWN_S
from tests.e2e.conftest import CliRun, badgetrack_cli
from tests.live_server import free_port
from tests.ops.cli import REPO, cli_env
from tests.ops.load import WebhookLoad
from tests.ops.outage import stored_frames

# Longer than the test's own reaction to /readyz turning 503 (a poll, then the load threads
# noticing) takes on a loaded machine, so that no request starts after the drain ended.
DRAIN_S = 4.0


def started_workers(run: CliRun, count: int, deadline: float) -> list[int]:
    """The pids of the ``count`` server processes once each has completed its startup."""
    while run.stderr.count("Application startup complete") < count:
        assert run.process.poll() is None and time.monotonic() < deadline, run.stderr
        time.sleep(0.1)
    return [int(pid) for pid in re.findall(r"Started server process \[(\d+)\]", run.stderr)]


@pytest.mark.parametrize(("workers", "signalled"), [(1, "parent"), (2, "parent"), (2, "control-group")])
def test_sigterm_under_load_loses_no_acknowledged_uplink(database_url: str, workers: int, signalled: str) -> None:
    port = free_port()
    ingest = f"ingest-{secrets.token_hex(8)}"
    env = cli_env(DATABASE_URL=database_url, BADGETRACK_INGEST_TOKEN=ingest, BADGETRACK_SHUTDOWN_DRAIN_S=str(DRAIN_S))
    with badgetrack_cli(["serve", "--port", str(port), "--workers", str(workers)], cwd=REPO, env=env) as run:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 90
        pids = started_workers(run, workers, deadline)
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
        if signalled == "control-group":
            for pid in pids:
                os.kill(pid, signal.SIGTERM)
        signalled_at = time.monotonic()
        while httpx.get(f"{base}/readyz", timeout=5).status_code == 200:  # the load balancer's health check
            assert time.monotonic() - signalled_at < DRAIN_S, "not draining"
            time.sleep(0.1)
        load.route_away()
        served_while_draining = load.count(200)
        run.process.wait(timeout=DRAIN_S + GRACEFUL_SHUTDOWN_S + 20)
        exit_s = time.monotonic() - signalled_at
        answers = load.stop()
    assert run.process.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    # Every worker drained and ran its app's shutdown (background jobs, webhook leases).
    assert run.stderr.count("draining before shutdown") == workers, run.stderr
    assert run.stderr.count("Application shutdown complete") == workers, run.stderr
    # Bounded by the graceful timeout plus the interpreter's own exit (its final garbage
    # collections take seconds on this shared machine, after "Application shutdown complete").
    assert exit_s < DRAIN_S + GRACEFUL_SHUTDOWN_S + 20
    failed = [(answer.status, answer.error, f"sent {answer.sent_at - signalled_at:+.2f} s from the signal",
               f"took {answer.elapsed_s:.2f} s") for answer in answers if answer.status != 200]
    errors = [line for line in run.stderr_lines if "level=ERROR" in line]
    assert failed == [], errors  # no reset, no refusal, no 5xx
    stored = stored_frames(database_url)
    accepted = [(answer.dev_eui, answer.f_cnt) for answer in answers if answer.status == 200]
    assert [frame for frame in accepted if stored.get(frame) != 1] == []
    print(f"\nSIGTERM ({signalled}) under load, {workers} worker(s): {len(accepted)} x 200 all stored "
          f"({served_while_draining} by the time the drain was seen), none refused or reset, exit 0 in {exit_s:.1f} s")
