"""The environment of a ``badgetrack`` subprocess in the operations tests: the test run's own,
without any badgetrack, PostgreSQL-container or metrics setting of the machine, plus ``values``."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
_PREFIXES = ("BADGETRACK_", "POSTGRES_", "PROMETHEUS_")


def cli_env(**values: str) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if not key.startswith(_PREFIXES) and key != "DATABASE_URL"}
    env.update(values)
    return env
