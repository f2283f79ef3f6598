"""Engine and session factories for SQLite (embedded default) and PostgreSQL (production)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event, make_url
from sqlalchemy.orm import Session, sessionmaker

# Execution option: begin SQLite transactions with BEGIN IMMEDIATE (take the writer lock up front).
SQLITE_IMMEDIATE = "badgetrack_sqlite_immediate"


def make_engine(database_url: str) -> Engine:
    if database_url.startswith("sqlite"):
        engine = create_engine(database_url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
            # pysqlite's own implicit BEGIN is disabled, SQLAlchemy's "begin" event below emits it
            # (the recipe of SQLAlchemy's pysqlite docs), so that writers can ask for IMMEDIATE.
            dbapi_connection.isolation_level = None
            # WAL: readers do not block the ingest writer; foreign keys are off by default in SQLite.
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(connection: Connection) -> None:
            # A deferred transaction that reads and then writes can fail with SQLITE_BUSY at once
            # (no busy wait) when another writer got there first; IMMEDIATE waits for the lock.
            options = connection.get_execution_options()
            if options.get("isolation_level") == "AUTOCOMMIT":
                return
            connection.exec_driver_sql("BEGIN IMMEDIATE" if options.get(SQLITE_IMMEDIATE) else "BEGIN")

        return engine
    # psycopg 3 prepares a statement server-side after ``prepare_threshold`` executions on a
    # connection (its default, made explicit here): the ingest statements are built once with
    # constant SQL text, so each pooled connection plans them once (measured: ~0.4 ms of ~2.5 ms
    # per uplink on PostgreSQL; bench/RESULTS.md). Behind PgBouncer in transaction mode this needs
    # PgBouncer >= 1.21 (max_prepared_statements) or ``prepare_threshold=None``.
    # Pool: 10 + 20 overflow covers serve's thread pool and mqtt's workers per process; the
    # pre-ping (one empty query per checkout, ~0.05 ms on loopback) is kept: it turns a database
    # restart into a reconnect instead of a failed ingest.
    connect_args: dict[str, Any] = {}
    if make_url(database_url).get_driver_name() == "psycopg":
        connect_args["prepare_threshold"] = 5
    return create_engine(database_url, pool_size=10, max_overflow=20, pool_pre_ping=True, connect_args=connect_args)


def writer_engine(engine: Engine) -> Engine:
    """The same engine (same pool) whose transactions take SQLite's writer lock at BEGIN.

    For read-modify-write transactions (the ingest pipeline). No effect on PostgreSQL, where row
    locks serialise per badge instead.
    """
    if engine.dialect.name != "sqlite":
        return engine
    return engine.execution_options(**{SQLITE_IMMEDIATE: True})


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)
