"""Pagination shared by the list routes.

Archives that grow while they are read (uplinks, audit log) page newest first by keyset on their
increasing id: a cursor stays valid while rows are added, where an offset would shift. Small,
stable lists (facilities, badges) use limit/offset.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Annotated, Any, TypeVarTuple

from fastapi import Query
from sqlalchemy import Row, Select
from sqlalchemy.orm import InstrumentedAttribute, Session

Cursor = Annotated[int | None, Query(ge=0, le=2**62, description="from `next_cursor`")]
PageLimit = Annotated[int, Query(ge=1, le=1000)]
ListLimit = Annotated[int, Query(ge=1, le=10_000)]
ListOffset = Annotated[int, Query(ge=0, le=1_000_000)]

_Columns = TypeVarTuple("_Columns")


def newest_first(
    session: Session,
    query: Select[*_Columns],
    id_column: InstrumentedAttribute[int],
    *,
    cursor: int | None,
    limit: int,
) -> tuple[list[Row[*_Columns]], bool]:
    """At most ``limit`` rows of ``query`` with id below ``cursor``, highest id first, and whether
    more follow (one extra row is fetched to know, instead of a count)."""
    query = query.order_by(id_column.desc()).limit(limit + 1)
    if cursor is not None:
        query = query.where(id_column < cursor)
    rows = list(session.execute(query).all())
    return rows[:limit], len(rows) > limit


def filtered_newest_first(
    session: Session,
    query: Select[*_Columns],
    id_column: InstrumentedAttribute[int],
    *,
    facility: tuple[InstrumentedAttribute[int] | InstrumentedAttribute[int | None], int | None],
    equal: Sequence[tuple[InstrumentedAttribute[Any], object]] = (),
    since: tuple[InstrumentedAttribute[datetime], datetime | None] | None = None,
    cursor: int | None,
    limit: int,
) -> tuple[list[Row[*_Columns]], bool]:
    """:func:`newest_first` of an archive list route: rows of the facility scope (column, id;
    None: every facility), of each ``(column, value)`` in ``equal`` and from ``since`` = (column,
    time) on; a filter whose value is None is not applied."""
    facility_column, facility_id = facility
    if facility_id is not None:
        query = query.where(facility_column == facility_id)
    for column, value in equal:
        if value is not None:
            query = query.where(column == value)
    if since is not None and since[1] is not None:
        query = query.where(since[0] >= since[1])
    return newest_first(session, query, id_column, cursor=cursor, limit=limit)
