"""Small dialect-aware SQL helpers shared by the storage modules."""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from types import TracebackType
from typing import Any, cast
from weakref import WeakKeyDictionary

from sqlalchemy import ClauseElement, ColumnElement, Connection, Dialect, Select, Table, func, select, text
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session
from sqlalchemy.sql.compiler import SQLCompiler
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


class _Compiled:
    """One Core statement compiled for one dialect and one set of parameter names, with
    SQLAlchemy's own bind and result processors for its types (so the driver sees the values
    ``Connection.execute`` would give it, and rows come back as it would return them)."""

    def __init__(self, statement: ClauseElement, dialect: Dialect, keys: tuple[str, ...] | None) -> None:
        compiled = cast(SQLCompiler, statement.compile(dialect=dialect,
                                                      column_keys=list(keys) if keys is not None else None))
        self.sql = compiled.string
        binds = compiled.binds
        fixed = {name: bind.value for name, bind in binds.items() if not bind.required}
        missing = [name for name in binds if name not in fixed and (keys is None or name not in keys)]
        if keys is not None and missing:
            # A bind the parameters do not name (a Python-side column default SQLAlchemy would
            # compute per row): not handled here.
            raise ValueError(f"parameters {missing} are not given: use Connection.execute")
        self._fixed = fixed
        self._names = list(compiled.positiontup) if compiled.positional and compiled.positiontup else None
        self._processors = [(name, processor) for name, bind in binds.items()
                            if (processor := bind.type.dialect_impl(dialect).bind_processor(dialect)) is not None]
        columns = list(statement.selected_columns) if isinstance(statement, Select) else []
        self._types = [column.type.dialect_impl(dialect) for column in columns]
        self.row: Any = namedtuple("Row", [column.key for column in columns]) if columns else None  # type: ignore[misc]
        self._result: list[tuple[int, Any]] | None = None  # (index, processor), from the first description

    def parameters(self, values: Mapping[str, Any]) -> Any:
        merged = {**self._fixed, **values}
        for name, processor in self._processors:
            merged[name] = processor(merged[name])
        return merged if self._names is None else tuple(merged[name] for name in self._names)

    def rows(self, cursor: Any, dialect: Dialect) -> list[Any]:
        fetched = cursor.fetchall()
        if self._result is None:  # the driver's column types: read once (building them per execution is costly)
            self._result = [(index, processor) for index, (kind, column) in
                            enumerate(zip(self._types, cursor.description, strict=True))
                            if (processor := kind.result_processor(dialect, column[1])) is not None]
        assert self.row is not None
        make = self.row._make
        if not self._result:
            return [make(values) for values in fetched]
        processed = []
        for values in fetched:
            values = list(values)
            for index, processor in self._result:
                values[index] = processor(values[index])
            processed.append(make(values))
        return processed


# Per statement object (gone with it: a Pipeline's statements live as long as the Pipeline),
# per dialect and key set.
_COMPILED: WeakKeyDictionary[ClauseElement, dict[tuple[str, tuple[str, ...] | None], _Compiled]] = \
    WeakKeyDictionary()


def _compiled(statement: ClauseElement, dialect: Dialect, keys: tuple[str, ...] | None) -> _Compiled:
    variants = _COMPILED.get(statement)
    if variants is None:  # a race compiles it twice: harmless
        variants = _COMPILED[statement] = {}
    found = variants.get((dialect.name, keys))
    if found is None:
        found = variants[(dialect.name, keys)] = _Compiled(statement, dialect, keys)
    return found


def _raise_driver_error(connection: Connection, sql: str, error: Exception, cursor: Any) -> None:
    """A driver error raised as SQLAlchemy's (``OperationalError`` for an outage, with the SQLSTATE
    in ``orig``), a dropped connection invalidated, as ``Connection.execute`` does."""
    dialect = connection.dialect
    disconnect = dialect.is_disconnect(cast(Any, error), connection.connection.dbapi_connection, cursor)
    if disconnect:
        connection.invalidate(error)
    raise DBAPIError.instance(sql, None, error, dialect.loaded_dbapi.Error,
                              connection_invalidated=disconnect, dialect=dialect) from error


def _close_cursor(connection: Connection, cursor: Any) -> None:
    try:
        cursor.close()
    except connection.dialect.loaded_dbapi.Error:
        pass


def _on_driver(connection: Connection, sql: str, work: Any) -> Any:
    """``work(cursor)`` on the connection's DB-API cursor, in its transaction; a driver error is
    raised as SQLAlchemy's (``_raise_driver_error``)."""
    dbapi_connection = connection.connection.dbapi_connection
    assert dbapi_connection is not None
    cursor = dbapi_connection.cursor()
    try:
        return work(cursor)
    except connection.dialect.loaded_dbapi.Error as error:
        _raise_driver_error(connection, sql, error, cursor)
        raise AssertionError("unreachable") from None
    finally:
        _close_cursor(connection, cursor)


def _pipelines(connection: Connection) -> bool:
    """Whether the connection's driver is psycopg 3 with libpq's pipeline mode."""
    if connection.dialect.driver != "psycopg":
        return False
    from psycopg import Pipeline  # here: SQLite-only installs need not import psycopg at all

    return bool(Pipeline.is_supported())


@contextmanager
def _driver_pipeline(connection: Connection, sql: str) -> Iterator[Any]:
    """The DB-API connection in psycopg's pipeline mode: statements are sent without waiting for
    their results, which arrive at the end in one round trip (the pipeline's Sync); driver errors
    raised as SQLAlchemy's (``_raise_driver_error``), inside the block or at its end."""
    dbapi_connection = connection.connection.dbapi_connection
    assert dbapi_connection is not None
    try:
        with dbapi_connection.pipeline():
            yield dbapi_connection
    except connection.dialect.loaded_dbapi.Error as error:
        _raise_driver_error(connection, sql, error, None)


def driver_statement_and_rows(
    connection: Connection, sql: str, statement: Select[Any], parameters: Mapping[str, Any]
) -> list[Any]:
    """``driver_statement(connection, sql)`` then ``driver_rows(connection, statement, parameters)``
    in ONE round trip on psycopg (a pipeline), where they were two, each costing psycopg's wait and
    PostgreSQL's reading of a message of its own. (The transaction's BEGIN, which psycopg sends
    before the first statement on an idle connection, keeps its own: psycopg syncs after it even in
    a pipeline.) Elsewhere, one after the other."""
    if not _pipelines(connection):
        driver_statement(connection, sql)
        return driver_rows(connection, statement, parameters)
    compiled = _compiled(statement, connection.dialect, None)
    values = compiled.parameters(parameters)
    dbapi_connection = connection.connection.dbapi_connection
    assert dbapi_connection is not None
    first, second = dbapi_connection.cursor(), dbapi_connection.cursor()
    try:
        with _driver_pipeline(connection, compiled.sql):
            first.execute(sql)
            second.execute(compiled.sql, values)
        return compiled.rows(second, connection.dialect)  # the results arrived with the pipeline's end
    finally:
        _close_cursor(connection, first)
        _close_cursor(connection, second)


class DriverWrites:
    """Several ``driver_executemany`` in ONE psycopg pipeline: every row of every statement sent,
    then one Sync and the results (row counts) read once, where each executemany opened, synced
    and closed a pipeline of its own (a round trip and psycopg's pipeline set-up each; 15-22 % of
    the committer threads' samples at 333 uplinks/s, bench/RESULTS.md). Elsewhere (SQLite), each
    ``executemany`` runs at once.

    The row counts are known only once the block has ended: ``executemany`` returns an index into
    ``counts``. A failed statement fails the block (the transaction is then aborted anyway): its
    error, as SQLAlchemy's, is raised at the block's end or by a later ``executemany``.
    """

    def __init__(self, connection: Connection) -> None:
        self._connection = connection
        self._pipelined = _pipelines(connection)
        self._cursors: list[Any] = []
        self.counts: list[int] = []
        self._pipeline: Any = None

    def __enter__(self) -> DriverWrites:
        if self._pipelined:
            self._pipeline = _driver_pipeline(self._connection, "-- batched writes")
            self._dbapi = self._pipeline.__enter__()
        return self

    def executemany(self, statement: ClauseElement, rows: Sequence[Mapping[str, Any]]) -> int:
        """Queue (psycopg) or run ``statement`` for ``rows``; the index of its count in ``counts``."""
        index = len(self.counts)
        self.counts.append(0)
        if not rows:
            return index
        if not self._pipelined:
            self.counts[index] = driver_executemany(self._connection, statement, rows)
            return index
        cursor = self._dbapi.cursor()
        self._cursors.append((index, cursor))
        try:
            _send_rows(cursor, *_rows_parameters(self._connection.dialect, statement, rows))
        except self._connection.dialect.loaded_dbapi.Error as error:
            _raise_driver_error(self._connection, "-- batched writes", error, cursor)
        return index

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        if self._pipeline is None:
            return
        try:
            self._pipeline.__exit__(kind, error, traceback)
            if kind is None:
                for index, cursor in self._cursors:
                    self.counts[index] = int(cursor.rowcount)
        finally:
            for _index, cursor in self._cursors:
                _close_cursor(self._connection, cursor)


def driver_rows(connection: Connection, statement: Select[Any], parameters: Mapping[str, Any]) -> list[Any]:
    """``connection.execute(statement, parameters).all()`` for a statement of the hot path, on the
    driver's cursor: compiled once per dialect, SQLAlchemy's type processing, rows as named tuples.

    Measured (docs/storage.md): the batch's lock statement 0.31 → 0.11 ms of CPU; most of the
    difference is SQLAlchemy's execution context and result set-up, and psycopg building the
    cursor's description (33 column objects) for it on every execution."""
    compiled = _compiled(statement, connection.dialect, None)
    values = compiled.parameters(parameters)

    def run(cursor: Any) -> list[Any]:
        cursor.execute(compiled.sql, values)
        return compiled.rows(cursor, connection.dialect)

    return cast(list[Any], _on_driver(connection, compiled.sql, run))


def driver_executemany(connection: Connection, statement: ClauseElement, rows: Sequence[Mapping[str, Any]]) -> int:
    """``connection.execute(statement, rows)`` (an INSERT or UPDATE, every row with the same keys)
    on the driver's cursor, compiled once per dialect and key set; returns the rows affected."""
    if not rows:
        return 0
    sql, values = _rows_parameters(connection.dialect, statement, rows)

    def run(cursor: Any) -> int:
        _send_rows(cursor, sql, values)
        return int(cursor.rowcount)

    return cast(int, _on_driver(connection, sql, run))


def _rows_parameters(
    dialect: Dialect, statement: ClauseElement, rows: Sequence[Mapping[str, Any]]
) -> tuple[str, list[Any]]:
    """``statement`` compiled for ``rows``' keys (once per dialect and key set) and each row's
    driver parameters."""
    compiled = _compiled(statement, dialect, tuple(rows[0]))
    return compiled.sql, [compiled.parameters(row) for row in rows]


def _send_rows(cursor: Any, sql: str, values: list[Any]) -> None:
    """One row as a plain execute, several as one executemany (psycopg pipelines them)."""
    if len(values) == 1:
        cursor.execute(sql, values[0])
    else:
        cursor.executemany(sql, values)


def driver_statement(connection: Connection, sql: str) -> None:
    """A statement without parameters or rows (``SET LOCAL ...``) on the driver's cursor, in the
    connection's transaction: one round trip, without SQLAlchemy's execution context."""
    _on_driver(connection, sql, lambda cursor: cursor.execute(sql))
