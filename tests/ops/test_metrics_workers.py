"""``serve --workers 2``: whichever worker answers the scrape reports what both ingested."""

from __future__ import annotations

import secrets
import signal
import time
from pathlib import Path

import httpx
import pytest

from tests.e2e.conftest import badgetrack_cli
from tests.live_server import free_port
from tests.ops.cli import REPO, cli_env
from tests.ops.test_health import sample, uplink_body

UPLINKS = 20


@pytest.mark.parametrize("operator_directory", [False, True], ids=["temporary", "operator-dir-not-made-yet"])
def test_metrics_of_every_worker_in_one_scrape(tmp_path: Path, operator_directory: bool) -> None:
    """With no directory configured ``serve`` makes a temporary one; an operator's
    ``PROMETHEUS_MULTIPROC_DIR`` that does not exist yet is made (it used to be a traceback at start)."""
    port = free_port()
    ingest = f"ingest-{secrets.token_hex(8)}"
    env = cli_env(DATABASE_URL=f"sqlite:///{tmp_path / 'workers.db'}", BADGETRACK_INGEST_TOKEN=ingest)
    if operator_directory:
        env["PROMETHEUS_MULTIPROC_DIR"] = str(tmp_path / "metrics" / "serve")
    with badgetrack_cli(["serve", "--port", str(port), "--workers", "2"], cwd=REPO, env=env) as run:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while run.stderr.count("Application startup complete") < 2:
            assert run.process.poll() is None and time.monotonic() < deadline, run.stderr
            time.sleep(0.1)
        t0 = int(time.time()) - 3600
        for f_cnt in range(UPLINKS):  # a new connection each: the kernel spreads them over the workers
            response = httpx.post(f"{base}/api/v1/ingest/ttn", json=uplink_body(f_cnt, t0 + 30 * f_cnt),
                                  headers={"Authorization": f"Bearer {ingest}"}, timeout=30)
            assert response.status_code == 200 and response.json()["status"] == "processed", response.text
        scrapes = [httpx.get(f"{base}/metrics", timeout=30).text for _ in range(6)]
        run.process.send_signal(signal.SIGTERM)
        run.process.wait(timeout=30)
    assert run.process.returncode == 0, run.stderr
    counts = [sample(text, "badgetrack_uplinks_total", network="ttn", outcome="processed") for text in scrapes]
    assert counts == [UPLINKS] * len(scrapes)
    assert all(sample(text, "badgetrack_ingest_duration_seconds_count") == UPLINKS for text in scrapes)
