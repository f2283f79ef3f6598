"""``badgetrack demo`` in a subprocess, as a user starts it, for the end-to-end and browser tests
and the README screenshots: its own SQLite file, its banner read for the admin token."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tests.e2e.conftest import CliRun, badgetrack_cli
from tests.live_server import free_port


@dataclass(frozen=True)
class DemoRun:
    run: CliRun
    base_url: str
    token: str
    banner: str  # what it printed up to "Ctrl-C stops the demo."

    @property
    def page_url(self) -> str:
        return f"{self.base_url}/dashboard/#token={self.token}"


@contextmanager
def running_demo(directory: Path, *, badges: int, speed: float, duration_s: float) -> Iterator[DemoRun]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_") and k != "DATABASE_URL"}
    env["DATABASE_URL"] = f"sqlite:///{directory / 'demo.db'}"
    args = ["demo", "--port", str(port), "--badges", str(badges), "--speed", str(speed), "--duration", str(duration_s)]
    with badgetrack_cli(args, cwd=directory, env=env) as run:
        assert run.process.stdout is not None
        banner = ""
        for line in run.process.stdout:
            banner += line
            if "Ctrl-C" in line:
                break
        token = re.search(r"token\s+(\S+)", banner)
        assert token, banner + run.stderr
        yield DemoRun(run, f"http://127.0.0.1:{port}", token.group(1), banner)
