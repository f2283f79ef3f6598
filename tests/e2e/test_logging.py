"""What the log holds: our loggers at BADGETRACK_LOG_LEVEL and libraries at WARNING, and no
token in any line (the live stream's ``?token=``, uvicorn's access log, a bad bearer header)."""

from __future__ import annotations

import asyncio
import io
import logging
import secrets
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets

from app.cli.main import OUR_LOGGERS, SERVER_LOGGERS, configure_logging
from tests.e2e.conftest import badgetrack_cli
from tests.e2e.test_cli import REPO, _env
from tests.live_server import free_port


@pytest.fixture
def restored_logging() -> Iterator[None]:
    """configure_logging changes process-wide state: put it back for the other tests."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    levels = {name: logging.getLogger(name).level for name in (*OUR_LOGGERS, *SERVER_LOGGERS)}
    try:
        yield
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
        for name, saved in levels.items():
            logging.getLogger(name).setLevel(saved)


def test_debug_reaches_our_loggers_only(restored_logging: None) -> None:
    import numba

    stream = io.StringIO()
    configure_logging("DEBUG", stream)

    @numba.njit(cache=False)
    def double(x: float) -> float:  # a fresh compile: numba logs every pass at DEBUG
        return 2.0 * x

    assert double(2.0) == 4.0
    logging.getLogger("app.pipeline.ingest").debug("ours at debug")
    logging.getLogger("fusion.ekf").debug("fusion at debug")
    logging.getLogger("uvicorn").info("server at info")  # uvicorn.error: levelled by other tests
    logging.getLogger("numba.core.byteflow").warning("a library's warning")
    lines = stream.getvalue().splitlines()
    assert any("ours at debug" in line for line in lines)
    assert any("fusion at debug" in line for line in lines)
    assert any("server at info" in line for line in lines)
    assert any("a library's warning" in line for line in lines)  # warnings still pass
    noise = [line for line in lines if " level=DEBUG " in line and not line.split(" logger=")[1].startswith(
        tuple(f"{name}" for name in OUR_LOGGERS))]
    assert noise == [], noise[:5]


def test_no_token_in_any_log_line(tmp_path: Path) -> None:
    port = free_port()
    admin = f"admin-{secrets.token_hex(12)}"
    wrong = f"bt_deadbeef_{secrets.token_hex(16)}"
    env = _env(DATABASE_URL=f"sqlite:///{tmp_path / 'logs.db'}", BADGETRACK_ADMIN_TOKEN=admin,
               BADGETRACK_LOG_LEVEL="DEBUG")
    with badgetrack_cli(["serve", "--port", str(port)], cwd=REPO, env=env) as run:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while not any("Application startup complete" in line for line in run.stderr_lines):
            assert run.process.poll() is None and time.monotonic() < deadline, run.stderr
            time.sleep(0.1)
        assert httpx.get(f"{base}/api/v1/badges", params={"token": admin}).status_code == 401  # query: not for HTTP
        assert httpx.get(f"{base}/api/v1/badges", headers={"Authorization": f"Bearer {wrong}"}).status_code == 401

        async def stream() -> str:
            async with websockets.connect(f"ws://127.0.0.1:{port}/api/v1/live?token={admin}") as connection:
                await connection.send('{"ping": 1}')
                return str(await connection.recv())

        assert "pong" in asyncio.run(stream())
        time.sleep(0.5)  # the close's log line
        run.process.send_signal(signal.SIGTERM)
        run.process.wait(timeout=20)
    log = run.stderr
    assert "live stream opened" in log and "/api/v1/live" in log and "/api/v1/badges" in log, log
    assert admin not in log and wrong not in log, [line for line in log.splitlines() if admin in line or wrong in line]
    assert "token=[redacted]" in log
