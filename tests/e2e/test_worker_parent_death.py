"""``serve --workers N`` whose parent is killed with SIGKILL: the workers exit by themselves
(app/cli/parent_watch.py), so the port is free and the next ``serve`` starts."""

from __future__ import annotations

import os
import re
import secrets
import signal
import time
from pathlib import Path

import httpx

from tests.e2e.conftest import CliRun, badgetrack_cli
from tests.e2e.test_cli import REPO, _env
from tests.live_server import free_port


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return re.search(r"^State:\s+Z", status, re.MULTILINE) is None  # a zombie has exited


def _workers_started(run: CliRun, count: int) -> list[int]:
    deadline = time.monotonic() + 60
    while len(re.findall(r"Application startup complete", run.stderr)) < count:
        assert run.process.poll() is None, run.stderr
        assert time.monotonic() < deadline, run.stderr
        time.sleep(0.1)
    return [int(pid) for pid in re.findall(r"Started server process \[(\d+)\]", run.stderr)]


def test_workers_exit_when_the_parent_is_killed(tmp_path: Path) -> None:
    port = free_port()
    admin = f"admin-{secrets.token_hex(8)}"
    env = _env(DATABASE_URL=f"sqlite:///{tmp_path / 'orphans.db'}", BADGETRACK_ADMIN_TOKEN=admin)
    workers: list[int] = []
    try:
        with badgetrack_cli(["serve", "--port", str(port), "--workers", "2"], cwd=REPO, env=env) as run:
            workers = _workers_started(run, 2)
            assert len(workers) == 2 and run.process.pid not in workers, run.stderr
            run.process.send_signal(signal.SIGKILL)
            run.process.wait(timeout=10)
            deadline = time.monotonic() + 20
            while any(_alive(pid) for pid in workers):
                assert time.monotonic() < deadline, f"workers {workers} still running after their parent died"
                time.sleep(0.1)
        with badgetrack_cli(["serve", "--port", str(port)], cwd=REPO, env=env) as again:
            _workers_started(again, 1)
            response = httpx.get(f"http://127.0.0.1:{port}/api/v1/badges", headers={"Authorization": f"Bearer {admin}"})
            assert response.status_code == 200
            again.process.send_signal(signal.SIGTERM)
            again.process.wait(timeout=20)
        assert again.process.returncode == 0, again.stderr
        assert "address already in use" not in again.stderr.lower()
    finally:
        for pid in workers:  # only the workers this test started, if they outlived the test
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
