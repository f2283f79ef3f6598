"""Readiness of one ``serve`` process: is the database reachable, its schema at the head revision,
and are the process's background jobs alive?

The database check runs on a thread of its own and is awaited for at most ``timeout_s``: a stalled
PostgreSQL (SIGSTOP, a full disk, a network partition) makes a query hang rather than fail, and a
load balancer's probe must get its 503 in time. One check at a time: callers that come while one
is running wait for that one (with their own timeout), so that a hung check does not pile up
threads. The ingest deadline (``app.api.outage``) asks the same question, through
:meth:`Readiness.database_stalled`, which tells a stalled database from a busy server.

On PostgreSQL the check has a connection of its own, outside the application's pool: through the
pool it waited for a free connection under load and paid the pool's pre-ping, a second round trip,
so that a server whose CPU or pool was saturated answered "database not answering" (issue 11's
soak), and its transaction's BEGIN and ROLLBACK and psycopg's PREPARE (from the 5th run) were
more. Its one query is the only round trip now; a connection the database dropped (a restart) is
replaced at once, within the same check.

Every connection the application's pool gets back after its use is the database having answered
(``answered_s``): a server with work in flight sees it many times a second, a stalled database
never.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.exc import DBAPIError

from app.db.migrate import head_revision

Alive = Callable[[], bool]


class Readiness:
    def __init__(self, engine: Engine, jobs: Mapping[str, Alive], *, timeout_s: float = 0.8) -> None:
        self._engine = engine
        # PostgreSQL: one connection of the check's own (the check runs one at a time), no pre-ping,
        # autocommit (no BEGIN before the query, no ROLLBACK after it), never a prepared statement
        # (psycopg prepares a query on its 5th run: a round trip of its own): one round trip.
        self._probe_engine = engine
        if engine.dialect.name == "postgresql":
            connect_args = {"prepare_threshold": None} if engine.dialect.driver == "psycopg" else {}
            self._probe_engine = create_engine(engine.url, pool_size=1, max_overflow=0, isolation_level="AUTOCOMMIT",
                                               connect_args=connect_args)
        self._jobs = dict(jobs)
        self.timeout_s = timeout_s
        self._head = head_revision()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="readiness")
        self._running: Future[str | None] | None = None
        self.answered_s = time.monotonic()  # when the database last answered this process (monotonic)
        event.listen(engine, "checkin", self._checked_in)
        self.draining = False  # SIGTERM received: out of the load balancer before the listener closes

    def _checked_in(self, dbapi_connection: Any, _record: Any) -> None:
        """A pooled connection back after its use: the database answered its last statement
        (a connection invalidated by an error comes back as None: not an answer)."""
        if dbapi_connection is not None:
            self.answered_s = time.monotonic()

    def _query(self) -> Any:
        with self._probe_engine.connect() as connection:  # Alembic's own reader logs at INFO per call
            return connection.execute(text("SELECT version_num FROM alembic_version")).scalar()

    def _database_problem(self) -> str | None:
        """None when the database answers with the head revision, else why not."""
        try:
            try:
                revision = self._query()
            except DBAPIError as error:
                if not error.connection_invalidated:
                    raise
                revision = self._query()  # the database dropped the check's connection: a new one
        except Exception as error:  # noqa: BLE001 - any failure of the check is the reason to report
            return f"database unavailable: {type(error).__name__}"
        self.answered_s = time.monotonic()
        if revision != self._head:
            return f"schema at revision {revision}, expected {self._head} (run badgetrack migrate)"
        return None

    def _check(self) -> Future[str | None]:
        """The running check, or a new one."""
        if self._running is None or self._running.done():
            self._running = self._executor.submit(self._database_problem)
        return self._running

    async def database_problem(self, timeout_s: float | None = None) -> str | None:
        """Why the database is not usable (None: it answered, at the head revision), within
        ``timeout_s`` (default: the readiness timeout). Event-loop thread only."""
        limit_s = self.timeout_s if timeout_s is None else timeout_s
        try:
            return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(self._check())), limit_s)
        except TimeoutError:
            return f"database not answering within {limit_s:g} s"

    async def database_stalled(self, window_s: float) -> str | None:
        """Why the database is not usable (None: it answers) for a request past its deadline,
        telling a stalled database from a busy server. Event-loop thread only.

        The check's answer, if it comes, decides (None, or the problem it found). Without one,
        the database counts as stalled once ``window_s`` has passed since this was asked *and*
        the database has answered nothing else of this process for ``window_s`` either. A busy
        server keeps getting answers (its batches commit, its pool gets its connections back)
        and is left to finish however slow the check is; a stalled one answers nothing, and is
        found so ``window_s`` after its request's deadline. (Counting the window from when the
        check's thread began to wait, rather than from the request's deadline, added the
        thread's scheduling delay, 0.27 s under CI's load, to every stalled verdict; the pool's
        answers are what tells a busy server apart.)"""
        answer = asyncio.wrap_future(self._check())
        asked_s = time.monotonic()
        while True:
            now_s = time.monotonic()
            wake_s = max(asked_s, self.answered_s) + window_s
            if wake_s <= now_s:
                return f"database not answering within {window_s:g} s"
            try:
                return await asyncio.wait_for(asyncio.shield(answer), wake_s - now_s)
            except TimeoutError:
                continue

    async def problems(self) -> list[str]:
        """Every reason the process is not ready (empty: ready)."""
        found = ["shutting down"] if self.draining else []
        found += [f"background job {name} not running" for name, alive in self._jobs.items() if not alive()]
        problem = await self.database_problem()
        return found if problem is None else [*found, problem]

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
        if self._probe_engine is not self._engine:
            self._probe_engine.dispose()
