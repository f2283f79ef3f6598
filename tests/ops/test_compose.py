"""``docker-compose.yml`` checked by a real Compose implementation (``docker-compose config``
needs no Docker daemon): valid, and the deployment the documentation describes."""

from __future__ import annotations

import subprocess
from typing import Any

import yaml

from tests.ops.cli import REPO, cli_env
from tests.tools import require_tool


def _compose(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    program = require_tool("docker-compose", "docker-compose.yml")
    return subprocess.run([program, "-f", str(REPO / "docker-compose.yml"), *args], cwd=REPO, env=cli_env(**env),
                          capture_output=True, text=True, timeout=120)


def test_compose_file_is_valid_and_needs_a_database_password() -> None:
    assert _compose("config", "-q", POSTGRES_PASSWORD="secret").returncode == 0
    refused = _compose("config", "-q")
    assert refused.returncode != 0 and "POSTGRES_PASSWORD" in refused.stderr


def test_compose_runs_two_api_workers_and_the_ingester_behind_readiness_checks() -> None:
    result = _compose("config", POSTGRES_PASSWORD="secret")
    assert result.returncode == 0, result.stderr
    services: dict[str, Any] = yaml.safe_load(result.stdout)["services"]
    assert set(services) == {"postgres", "redis", "mosquitto", "api", "mqtt-ingest"}
    assert all("healthcheck" in service for service in services.values())
    api = services["api"]
    assert api["command"][:2] == ["badgetrack", "serve"] and api["command"][-2:] == ["--workers", "2"]
    assert any("/readyz" in part for part in api["healthcheck"]["test"])
    assert services["mqtt-ingest"]["command"][:2] == ["badgetrack", "mqtt"]
    assert services["mqtt-ingest"]["depends_on"]["api"]["condition"] == "service_healthy"
    assert "secret@postgres/badgetrack" in api["environment"]["DATABASE_URL"]
