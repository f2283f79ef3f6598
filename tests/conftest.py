"""Shared fixtures: a fresh, migrated database on SQLite and (where configured) PostgreSQL.

``TEST_DATABASE_URL`` points at a PostgreSQL server (CI sets it, see ``.ci/run``); each test that
asks for ``database_url`` gets a database of its own there, created from that URL and dropped
afterwards. Without it the PostgreSQL variant is skipped, except under CI, where that is an error.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.databases import fresh_postgres_database

BACKENDS = ["sqlite", "postgresql"]


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile (or load) the filter's kernels once, before any test. Every server a test starts
    loads them at start-up (``Pipeline.warm_up``) within that test's start-up timeout, from the
    numba cache this fills: on a fresh checkout compiling them takes 20-40 s."""
    from fusion.warmup import warm_up

    warm_up()


def _postgres_admin_url() -> str | None:
    url = os.environ.get("TEST_DATABASE_URL")
    if not url and os.environ.get("CI"):
        raise RuntimeError("CI must set TEST_DATABASE_URL: the suite runs against PostgreSQL too")
    return url


@contextmanager
def backend_database(backend: str, directory: Path) -> Iterator[str]:
    """A URL of an empty database of ``backend`` (one of :data:`BACKENDS`): a file in
    ``directory`` for SQLite, a PostgreSQL database of its own (dropped afterwards) otherwise.
    Skips the PostgreSQL variant without ``TEST_DATABASE_URL`` (under CI that is an error)."""
    if backend == "sqlite":
        yield f"sqlite:///{directory / 'badgetrack.db'}"
        return
    admin_url = _postgres_admin_url()
    if admin_url is None:
        pytest.skip("TEST_DATABASE_URL not set: PostgreSQL variant skipped outside CI")
    with fresh_postgres_database(admin_url) as url:
        yield url


@pytest.fixture(params=BACKENDS)
def empty_database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A URL of an empty database of each backend (no schema yet)."""
    with backend_database(request.param, tmp_path) as url:
        yield url


@pytest.fixture
def database_url(empty_database_url: str) -> str:
    """A URL of a fresh database of each backend, migrated to the newest schema."""
    from app.db.migrate import upgrade

    upgrade(empty_database_url)
    return empty_database_url
