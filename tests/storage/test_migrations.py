"""The migrations build exactly the schema of app/db/models.py, on SQLite and PostgreSQL."""

from __future__ import annotations

from datetime import date

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text

from app.db import partitions
from app.db.engine import make_engine
from app.db.migrate import current_revision, head_revision, upgrade
from app.db.models import Base


def test_upgrade_creates_the_models_schema(empty_database_url: str) -> None:
    upgrade(empty_database_url)
    engine = make_engine(empty_database_url)
    try:
        assert current_revision(engine) == head_revision()
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            diff = compare_metadata(context, Base.metadata)
            assert diff == []
            inspector = inspect(connection)
            # Autogenerate does not compare primary keys: check the composite ones explicitly.
            for table in Base.metadata.sorted_tables:
                expected = [column.name for column in table.primary_key.columns]
                assert inspector.get_pk_constraint(table.name)["constrained_columns"] == expected, table.name
            assert set(inspector.get_table_names()) >= {t.name for t in Base.metadata.sorted_tables}
    finally:
        engine.dispose()


def test_upgrade_twice_is_a_no_op(empty_database_url: str) -> None:
    upgrade(empty_database_url)
    upgrade(empty_database_url)
    engine = make_engine(empty_database_url)
    try:
        assert current_revision(engine) == head_revision()
    finally:
        engine.dispose()


def test_postgres_tables_are_partitioned_and_partitions_come_and_go(database_url: str) -> None:
    engine = make_engine(database_url)
    try:
        if engine.dialect.name != "postgresql":
            partitions.ensure_days(engine, {date(2026, 1, 1)})  # no-op, must not fail
            assert partitions.drop_partitions_before(engine, date(2030, 1, 1)) == []
            return
        with engine.connect() as connection:
            strategies = dict(connection.execute(text(
                "SELECT c.relname, p.partstrat FROM pg_partitioned_table p JOIN pg_class c ON c.oid = p.partrelid"
            )).all())
        assert strategies == {"uplinks": "r", "track_chunks": "r"}
        days = {date(2026, 3, 1), date(2026, 3, 2)}
        partitions.ensure_days(engine, days)
        partitions.ensure_days(engine, days)  # cached: no second CREATE
        with engine.connect() as connection:
            assert set(partitions.existing_partitions(connection, "uplinks")) == days
            assert set(partitions.existing_partitions(connection, "track_chunks")) == days
            # A row of 2 March lands in its partition, by timestamp bound in UTC.
            connection.execute(text(
                "INSERT INTO facilities (name, origin_alt_m, timezone, accuracy_target_m, offline_timeout_s,"
                " retention_days, created_at) VALUES ('f', 0, 'UTC', 10, 900, 90, now())"))
            connection.execute(text(
                "INSERT INTO badges (dev_eui, facility_id, active, first_seen_at) VALUES ('00', 1, true, now())"))
            connection.execute(text(
                "INSERT INTO track_chunks (badge_id, t_start, uplink_id, t_end, n_points, time_s, lat_deg, lon_deg,"
                " heading_deg, accuracy_m, state_after) VALUES (1, '2026-03-02 23:59:59+00', 1,"
                " '2026-03-03 00:00:29+00', 0, '', '', '', '', '', '')"))
            where = connection.execute(text("SELECT tableoid::regclass::text FROM track_chunks")).scalar_one()
            assert where == "track_chunks_p20260302"
            connection.commit()
        dropped = partitions.drop_partitions_before(engine, date(2026, 3, 2))
        assert sorted(dropped) == ["track_chunks_p20260301", "uplinks_p20260301"]
        with engine.connect() as connection:
            assert set(partitions.existing_partitions(connection, "uplinks")) == {date(2026, 3, 2)}
            assert connection.execute(text("SELECT count(*) FROM track_chunks")).scalar_one() == 1
        # Recreating a dropped day works (the cache forgot it).
        partitions.ensure_days(engine, {date(2026, 3, 1)})
        with engine.connect() as connection:
            assert date(2026, 3, 1) in partitions.existing_partitions(connection, "uplinks")
    finally:
        engine.dispose()
