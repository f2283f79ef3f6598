"""Readiness of one ``serve`` process: is the database reachable, its schema at the head revision,
and are the process's background jobs alive?

The database check runs on a thread of its own and is awaited for at most ``timeout_s``: a stalled
PostgreSQL (SIGSTOP, a full disk, a network partition) makes a query hang rather than fail, and a
load balancer's probe must get its 503 in time. One check at a time: callers that come while one
is running wait for that one (with their own timeout), so that a hung check does not pile up
threads. The ingest deadline (``app.api.outage``) asks the same question.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor

from sqlalchemy import Engine, text

from app.db.migrate import head_revision

Alive = Callable[[], bool]


class Readiness:
    def __init__(self, engine: Engine, jobs: Mapping[str, Alive], *, timeout_s: float = 0.8) -> None:
        self._engine = engine
        self._jobs = dict(jobs)
        self.timeout_s = timeout_s
        self._head = head_revision()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="readiness")
        self._running: Future[str | None] | None = None
        self.draining = False  # SIGTERM received: out of the load balancer before the listener closes

    def _database_problem(self) -> str | None:
        """None when the database answers with the head revision, else why not."""
        try:
            with self._engine.connect() as connection:  # Alembic's own reader logs at INFO per call
                revision = connection.execute(text("SELECT version_num FROM alembic_version")).scalar()
        except Exception as error:  # noqa: BLE001 - any failure of the check is the reason to report
            return f"database unavailable: {type(error).__name__}"
        if revision != self._head:
            return f"schema at revision {revision}, expected {self._head} (run badgetrack migrate)"
        return None

    async def database_problem(self, timeout_s: float | None = None) -> str | None:
        """Why the database is not usable (None: it answered, at the head revision), within
        ``timeout_s`` (default: the readiness timeout). Event-loop thread only."""
        if self._running is None or self._running.done():
            self._running = self._executor.submit(self._database_problem)
        limit_s = self.timeout_s if timeout_s is None else timeout_s
        try:
            return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(self._running)), limit_s)
        except TimeoutError:
            return f"database not answering within {limit_s:g} s"

    async def problems(self) -> list[str]:
        """Every reason the process is not ready (empty: ready)."""
        found = ["shutting down"] if self.draining else []
        found += [f"background job {name} not running" for name, alive in self._jobs.items() if not alive()]
        problem = await self.database_problem()
        return found if problem is None else [*found, problem]

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
