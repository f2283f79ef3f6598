"""Small dialect-aware SQL helpers shared by the storage modules."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import Table
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session
from sqlalchemy.sql.dml import Insert


def insert_ignore(
    session: Session, table: Table, values: Mapping[str, Any], conflict_columns: Sequence[str]
) -> Insert:
    """``INSERT ... ON CONFLICT (conflict_columns) DO NOTHING`` for the session's dialect.

    The race-safe half of get-or-create: concurrent creators do not fail, the loser inserts
    nothing (on PostgreSQL it waits for the winner's commit on the unique index first) and then
    selects the winner's row.
    """
    name = session.get_bind().dialect.name
    module = postgresql if name == "postgresql" else sqlite
    if name not in ("postgresql", "sqlite"):
        raise NotImplementedError(f"unsupported database dialect {name!r}")
    return module.insert(table).values(**values).on_conflict_do_nothing(index_elements=list(conflict_columns))
