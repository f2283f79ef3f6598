"""Small dialect-aware SQL helpers shared by the storage modules."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import ColumnElement, Connection, Dialect, Table, func, select, text
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session
from sqlalchemy.sql.dml import Insert


def insert_ignore(
    session: Session | Dialect, table: Table, values: Mapping[str, Any], conflict_columns: Sequence[str]
) -> Insert:
    """``INSERT ... ON CONFLICT (conflict_columns) DO NOTHING`` for the session's dialect.

    The race-safe half of get-or-create: concurrent creators do not fail, the loser inserts
    nothing (on PostgreSQL it waits for the winner's commit on the unique index first) and then
    selects the winner's row. ``values`` may be empty (or hold only SQL expressions): a statement
    built once and executed with parameter dictionaries skips SQLAlchemy's per-call statement
    construction and cache-key work on the hot path.
    """
    name = (session.get_bind().dialect if isinstance(session, Session) else session).name
    module = postgresql if name == "postgresql" else sqlite
    if name not in ("postgresql", "sqlite"):
        raise NotImplementedError(f"unsupported database dialect {name!r}")
    statement = module.insert(table)
    if values:
        statement = statement.values(**values)
    return statement.on_conflict_do_nothing(index_elements=list(conflict_columns))


def next_uplink_id(dialect: Dialect) -> ColumnElement[int]:
    """SQL expression for a new ``uplinks.id``, evaluated inside the INSERT itself.

    The model's Python-side default costs a round trip of its
    own on PostgreSQL (``SELECT nextval`` before the INSERT); inlined, the INSERT ... RETURNING id
    is the only statement. Same values: the BIGSERIAL sequence on PostgreSQL; on SQLite max + 1,
    race-free under the writer lock every ingest transaction holds (BEGIN IMMEDIATE).
    """
    if dialect.name == "postgresql":
        return func.nextval("uplinks_id_seq")
    from app.db.models import Uplink  # here, not at the top: keeps this helper module free of model imports

    return select(func.coalesce(func.max(Uplink.id), 0) + 1).scalar_subquery()


def allocate_uplink_ids(connection: Connection, count: int) -> list[int]:
    """``count`` new ``uplinks.id`` values in one round trip, for a batch's multi-row INSERT.

    PostgreSQL: drawn from the BIGSERIAL sequence (never reused, even if the batch rolls back;
    a group-commit batch draws them with its lock statement instead, and comes here only when it
    locked no stored badge);
    SQLite: max + 1 .. max + count, race-free under the writer lock of the batch's transaction
    (the same rule as ``next_uplink_id``).
    """
    if count <= 0:
        return []
    if connection.dialect.name == "postgresql":
        drawn = connection.execute(
            text("SELECT nextval('uplinks_id_seq') FROM generate_series(1, :count)"), {"count": count})
        return [int(value) for value in drawn.scalars()]
    from app.db.models import Uplink  # as in next_uplink_id

    highest = int(connection.execute(select(func.coalesce(func.max(Uplink.id), 0))).scalar_one())
    return list(range(highest + 1, highest + 1 + count))
