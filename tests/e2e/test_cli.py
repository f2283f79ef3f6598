"""The ``badgetrack`` console script as operators run it (subprocesses, real databases)."""

from __future__ import annotations

import logging
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, inspect

from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import Server, badgetrack_cli
from tests.live_server import free_port

REPO = Path(__file__).resolve().parents[2]
LOGFMT = re.compile(r"^ts=\S+Z level=[A-Z]+ logger=\S+ msg=")


def _env(**values: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_") and k != "DATABASE_URL"}
    env.update(values)
    return env


def _badgetrack(*args: str, env: dict[str, str], timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s
    )


def test_migrate_creates_the_schema_and_logs_key_value_lines(empty_database_url: str) -> None:
    result = _badgetrack("migrate", env=_env(DATABASE_URL=empty_database_url))
    assert result.returncode == 0, result.stderr
    engine = create_engine(empty_database_url)
    try:
        assert {"badges", "uplinks", "track_chunks", "api_keys"} <= set(inspect(engine).get_table_names())
    finally:
        engine.dispose()
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines and all(LOGFMT.match(line) for line in lines), result.stderr
    # Running it again is a no-op, not an error.
    assert _badgetrack("migrate", env=_env(DATABASE_URL=empty_database_url)).returncode == 0


def test_serve_migrates_then_serves_until_sigterm(tmp_path: Path) -> None:
    port = free_port()
    token = f"admin-{secrets.token_hex(8)}"
    env = _env(DATABASE_URL=f"sqlite:///{tmp_path / 'serve.db'}", BADGETRACK_ADMIN_TOKEN=token)
    with badgetrack_cli(["serve", "--port", str(port)], cwd=REPO, env=env) as run:
        deadline = time.monotonic() + 30
        while True:
            try:
                response = httpx.get(f"http://127.0.0.1:{port}/api/v1/badges",
                                     headers={"Authorization": f"Bearer {token}"})
                break
            except httpx.TransportError:
                assert run.process.poll() is None, run.stderr
                assert time.monotonic() < deadline, "server did not come up"
                time.sleep(0.1)
        assert response.status_code == 200 and response.json() == []
        assert httpx.get(f"http://127.0.0.1:{port}/openapi.json").status_code == 200
        run.process.send_signal(signal.SIGTERM)
        run.process.wait(timeout=20)
    assert run.process.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr


def test_serve_with_two_workers_ingests_through_both_and_stops_cleanly(tmp_path: Path) -> None:
    """``serve --workers 2``: two worker processes on one port, each with our logging, every
    webhook stored once whichever worker took it; a warning that the live stream needs Redis
    across workers; SIGINT stops both."""
    port = free_port()
    admin, ingest = f"admin-{secrets.token_hex(8)}", f"ingest-{secrets.token_hex(8)}"
    env = _env(DATABASE_URL=f"sqlite:///{tmp_path / 'workers.db'}", BADGETRACK_ADMIN_TOKEN=admin,
               BADGETRACK_INGEST_TOKEN=ingest)
    with badgetrack_cli(["serve", "--port", str(port), "--workers", "2"], cwd=REPO, env=env) as run:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while len([line for line in run.stderr_lines if "Application startup complete" in line]) < 2:
            assert run.process.poll() is None, run.stderr
            assert time.monotonic() < deadline, run.stderr
            time.sleep(0.1)
        t0 = int(time.time()) - 900
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {ingest}"}, timeout=30) as client:
            for f_cnt in range(20):  # a new connection each: spread over the workers by the kernel
                uplink = Uplink(t0=t0 + 30 * f_cnt, segments=(Segment(10, 30.0, 7.0, 2.0),))
                body = ttn_uplink_body(dev_eui="70b3d57ed00011ff", f_cnt=f_cnt, payload=encode_uplink(uplink),
                                       received_at=datetime.now(UTC))
                response = httpx.post(f"{base}/api/v1/ingest/ttn", json=body,
                                      headers={"Authorization": f"Bearer {ingest}"}, timeout=30)
                assert response.status_code == 200 and response.json()["status"] == "processed", response.text
            again = client.post("/api/v1/ingest/ttn", json=body)  # the last one again: a duplicate
            assert again.json()["status"] == "duplicate"
        uplinks = httpx.get(f"{base}/api/v1/uplinks", params={"badge": "70b3d57ed00011ff", "limit": 100},
                            headers={"Authorization": f"Bearer {admin}"}, timeout=30).json()["items"]
        assert len(uplinks) == 20
        run.process.send_signal(signal.SIGINT)
        run.process.wait(timeout=30)
    assert run.process.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr
    started = re.findall(r"Started server process \[(\d+)\]", run.stderr)
    assert len(set(started)) == 2, run.stderr  # two workers, each logging through our formatter
    assert "BADGETRACK_REDIS_URL" in run.stderr  # the warning: without Redis each streams its own


def test_reprocess_shows_progress_and_refuses_unknown_badges(server: Server) -> None:
    dev_eui = secrets.token_hex(8)
    t0 = int(time.time()) - 600
    with server.ingest() as client:
        for f_cnt in range(3):
            uplink = Uplink(t0=t0 + 10 * f_cnt, segments=(Segment(10, 10.0, 7.0, 2.0),))
            body = ttn_uplink_body(dev_eui=dev_eui, f_cnt=f_cnt, payload=encode_uplink(uplink),
                                   received_at=datetime.now(UTC))
            assert client.post("/api/v1/ingest/ttn", json=body).json()["status"] == "processed"
    env = _env(DATABASE_URL=server.settings.database_url)

    result = _badgetrack("reprocess", "--badge", dev_eui.upper(), env=env)
    assert result.returncode == 0, result.stderr
    assert "reprocess" in result.stderr and "1/1" in result.stderr
    finished = [line for line in result.stderr.splitlines() if 'msg="reprocess finished"' in line]
    assert finished and "badges=1" in finished[0] and "uplinks=3" in finished[0]

    unknown = _badgetrack("reprocess", "--badge", "ffffffffffffffff", env=env)
    assert unknown.returncode == 2 and "ffffffffffffffff" in unknown.stderr and "Traceback" not in unknown.stderr

    bad_time = _badgetrack("reprocess", "--since", "yesterday", env=env)
    assert bad_time.returncode == 2 and "RFC 3339" in bad_time.stderr


def _main(monkeypatch: pytest.MonkeyPatch, argv: list[str], **env: str) -> int:
    from app.cli.main import main
    from app.settings import get_settings

    for name in list(os.environ):
        if name.startswith("BADGETRACK_") or name == "DATABASE_URL":
            monkeypatch.delenv(name)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    get_settings.cache_clear()
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level  # main() configures logging: undo it after
    try:
        return main(argv)
    finally:
        get_settings.cache_clear()
        root.handlers[:] = handlers
        root.setLevel(level)


def test_operator_mistakes_are_one_line_errors_not_tracebacks(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    monkeypatch.chdir(tmp_path)  # no .env, and nothing created in the repository
    cases = [
        (["migrate"], {"BADGETRACK_ORIGIN": "north pole"}, 2, "BADGETRACK_ORIGIN"),
        (["migrate"], {"DATABASE_URL": f"postgresql+psycopg://nobody@127.0.0.1:{free_port()}/x"}, 1,
         "cannot use the database"),
        (["--log-level", "chatty", "migrate"], {}, 2, "unknown log level"),
        (["mqtt", "--url", "http://broker"], {}, 2, "mqtt://"),
        (["demo", "--speed", "0"], {}, 2, "positive"),
        (["demo", "--duration", "1000000", "--speed", "10"], {}, 2, "under a day"),
    ]
    for argv, env, code, message in cases:
        assert _main(monkeypatch, argv, **env) == code, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)
    assert not list(tmp_path.iterdir())  # none of them touched a database
