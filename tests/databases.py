"""Throw-away PostgreSQL databases for tests and benchmarks, created from an admin URL."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url


@contextmanager
def fresh_postgres_database(admin_url: str, prefix: str = "bt_test") -> Iterator[str]:
    """A new empty database on the server of ``admin_url``, dropped (connections and all) after."""
    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as connection:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def stored_uplinks(database_url: str) -> int:
    """How many raw uplinks the database at ``database_url`` holds (its own short-lived engine)."""
    from sqlalchemy import func, select

    from app.db.engine import make_engine, make_session_factory
    from app.db.models import Uplink

    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            return int(session.scalar(select(func.count()).select_from(Uplink)) or 0)
    finally:
        engine.dispose()
