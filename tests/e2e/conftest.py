"""A real badgetrack server on loopback (uvicorn + create_app) over each test database."""

from __future__ import annotations

import secrets
import subprocess
import sys
import threading
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.settings import Settings
from tests.live_server import live_server
from tests.mqtt.stand_in import LOOPBACK_PUSH

# Facility origin of the tests: fixed, so the local frame does not depend on delivery order
# (without BADGETRACK_ORIGIN it would be the first fix seen, which a shuffle changes).
ORIGIN = (-27.6008, -48.5187)


@dataclass
class CliRun:
    """A ``badgetrack`` subprocess; its stderr (the log) is collected by a thread as it comes."""

    process: subprocess.Popen[str]
    stderr_lines: list[str] = field(default_factory=list)

    @property
    def stderr(self) -> str:
        return "".join(self.stderr_lines)


@contextmanager
def badgetrack_cli(args: list[str], *, cwd: Path, env: Mapping[str, str]) -> Iterator[CliRun]:
    """``python -m app.cli <args>``, killed on the way out if the test did not stop it; the caller
    checks ``run.process.returncode`` and ``run.stderr`` afterwards."""
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", *args],
        cwd=cwd, env=dict(env), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    run = CliRun(process)
    drain = threading.Thread(target=lambda: run.stderr_lines.extend(process.stderr or []), daemon=True)
    drain.start()
    try:
        yield run
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        drain.join(timeout=5)


@dataclass
class Server:
    base_url: str
    app: Any
    settings: Settings
    ingest_token: str
    admin_token: str
    operator_token: str

    def client(self, token: str | None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=30.0)

    def ingest(self) -> httpx.Client:
        return self.client(self.ingest_token)

    def admin(self) -> httpx.Client:
        return self.client(self.admin_token)


def make_settings(database_url: str, **overrides: Any) -> Settings:
    values: dict[str, Any] = {
        "DATABASE_URL": database_url,
        "BADGETRACK_INGEST_TOKEN": f"ingest-{secrets.token_urlsafe(12)}",
        "BADGETRACK_ADMIN_TOKEN": f"admin-{secrets.token_urlsafe(12)}",
        "BADGETRACK_OPERATOR_TOKEN": f"operator-{secrets.token_urlsafe(12)}",
        "BADGETRACK_ORIGIN": f"{ORIGIN[0]},{ORIGIN[1]}",
        "BADGETRACK_MQTT_URL": None,  # no broker: ChirpStack badges cannot be reached
        # A database that answers, however slowly on a loaded CI machine, is not an outage: the
        # deadline still fires at 0.4 s, but its probe waits up to 10 s (tests/ops test outages).
        "BADGETRACK_INGEST_PROBE_S": 10,
    }
    values.update(overrides)
    return Settings(**values)


@contextmanager
def serve(database_url: str, **overrides: Any) -> Iterator[Server]:
    """The app of ``make_settings(database_url, **overrides)`` on a loopback port."""
    from app.api.app import create_app

    settings = make_settings(database_url, **overrides)
    app = create_app(settings)
    with live_server(app) as base_url:
        assert settings.ingest_token and settings.admin_token and settings.operator_token
        yield Server(base_url, app, settings, settings.ingest_token, settings.admin_token, settings.operator_token)


@pytest.fixture
def server(database_url: str) -> Iterator[Server]:
    with serve(database_url, **LOOPBACK_PUSH) as running:  # the TTS stand-in is on loopback
        yield running
