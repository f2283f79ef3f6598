"""The supervisor of ``serve --workers N`` (app/cli/supervisor.py): a worker that dies is
replaced (its live-process gauges dropped from the metrics directory, its counters kept), and a
stop is bounded: a worker that cannot stop (here: SIGSTOPped, as a hung process)
is killed once the stop timeout has passed, and the exit status says so."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import httpx

from app.cli.server import GRACEFUL_SHUTDOWN_S
from app.cli.supervisor import WORKER_EXIT_S
from tests.e2e.conftest import badgetrack_cli
from tests.e2e.test_worker_parent_death import _alive
from tests.live_server import free_port
from tests.ops.cli import REPO, cli_env
from tests.ops.test_graceful_shutdown import started_workers


def test_a_dead_worker_is_replaced_and_a_hung_one_killed_at_the_stop_timeout(tmp_path: Path) -> None:
    port = free_port()
    metrics_dir = tmp_path / "metrics"
    metrics_dir.mkdir()
    env = cli_env(DATABASE_URL=f"sqlite:///{tmp_path / 'supervised.db'}", PROMETHEUS_MULTIPROC_DIR=str(metrics_dir))
    pids: list[int] = []
    try:
        with badgetrack_cli(["serve", "--port", str(port), "--workers", "2"], cwd=REPO, env=env) as run:
            deadline = time.monotonic() + 90
            first, second = started_workers(run, 2, deadline)
            live_gauges = metrics_dir / f"gauge_livesum_{first}.db"  # its WebSocket clients
            assert live_gauges.exists() and (metrics_dir / f"counter_{first}.db").exists()
            os.kill(first, signal.SIGKILL)
            pids = [first, second, *started_workers(run, 3, deadline)[2:]]
            assert len(pids) == 3 and pids[2] not in (first, second), run.stderr
            assert "worker died; starting another" in run.stderr
            assert not live_gauges.exists() and (metrics_dir / f"counter_{first}.db").exists()
            assert httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=10).status_code == 200
            os.kill(second, signal.SIGSTOP)
            run.process.send_signal(signal.SIGTERM)
            signalled = time.monotonic()
            run.process.wait(timeout=GRACEFUL_SHUTDOWN_S + WORKER_EXIT_S + 20)
            exit_s = time.monotonic() - signalled
        assert run.process.returncode == 1, run.stderr
        assert GRACEFUL_SHUTDOWN_S + WORKER_EXIT_S <= exit_s < GRACEFUL_SHUTDOWN_S + WORKER_EXIT_S + 20
        assert "worker did not stop in time; killed" in run.stderr and f"pid={second}" in run.stderr
        assert run.stderr.count("Application shutdown complete") == 1, run.stderr  # the replacement's
        assert not any(_alive(pid) for pid in pids)
    finally:
        for pid in pids:  # only the workers this test started, if they outlived the test
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
