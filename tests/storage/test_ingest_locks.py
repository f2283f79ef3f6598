"""What the ingest transaction locks on PostgreSQL: the badge row, and nothing all the badges of a
facility share (a lock there would serialise a whole facility's ingest), plus the one-statement
shape of the in-order path."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import event, select, update

from app.db.models import Badge, Facility
from tests.storage.helpers import messages, pipeline_for, stored_chunks, walk


def test_ingest_does_not_lock_the_facility_row(database_url: str) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("row-level locking is PostgreSQL's; SQLite has one writer by design")
    sim = walk(61, 120.0)
    items = messages(sim, "ff00000000000041")
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        pipeline.ingest(items[0])
        with factory() as holder, holder.begin():
            badge = holder.scalars(select(Badge).where(Badge.dev_eui == "ff00000000000041")).one()
            # What an UPDATE of the facility's settings takes (FOR NO KEY UPDATE). The ingest's
            # foreign-key checks (FOR KEY SHARE) are compatible with it; FOR UPDATE on the
            # facility (e.g. a lock query without ``OF badges``) would conflict and block.
            holder.execute(select(Facility.id).where(Facility.id == badge.facility_id).with_for_update(key_share=True))
            with ThreadPoolExecutor(1) as pool:
                future = pool.submit(pipeline.ingest, items[1])
                try:
                    assert future.result(timeout=10).status == "processed"
                finally:
                    holder.rollback()


def test_in_order_uplink_costs_four_statements(database_url: str) -> None:
    """Badge lock (with the facility origin), raw INSERT ... RETURNING id (id drawn inside it),
    chunk INSERT, one badge UPDATE: no nextval or facility round trip, no re-select."""
    sim = walk(62, 300.0)
    items = messages(sim, "ff00000000000042")
    assert len(items) >= 4
    with pipeline_for(database_url) as (pipeline, factory, engine):
        pipeline.ingest(items[0])
        statements: list[str] = []

        @event.listens_for(engine, "before_cursor_execute")
        def count(_conn, _cursor, statement, _params, _context, _many) -> None:  # type: ignore[no-untyped-def]
            verb = statement.split(None, 1)[0].upper()
            if verb != "BEGIN":  # SQLite's BEGIN IMMEDIATE goes through a cursor too
                statements.append(verb)

        for item in items[1:]:
            before = len(statements)
            assert pipeline.ingest(item).status == "processed"
            assert statements[before:] == ["SELECT", "INSERT", "INSERT", "UPDATE"], statements[before:]
        event.remove(engine, "before_cursor_execute", count)
        assert len(stored_chunks(factory, "ff00000000000042")) >= len(items)


def test_origin_set_while_waiting_for_the_badge_lock_is_seen(database_url: str) -> None:
    """The window the lock query's snapshot leaves open: another transaction sets the facility's
    first origin and commits while this ingest waits for the badge row. PostgreSQL re-reads the
    locked badge row after the wait but not the joined facility row, so an origin still NULL in
    the lock query must be read again (else the uplink would be processed without a frame)."""
    if not database_url.startswith("postgresql"):
        pytest.skip("row-level locking is PostgreSQL's; SQLite has one writer by design")
    sim = walk(63, 600.0)
    items = messages(sim, "ff00000000000043")
    later = next(index for index, uplink in enumerate(sim.uplinks) if index > 0 and uplink.fix is None
                 and uplink.segments)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        for item in items[:later]:
            pipeline.ingest(item)
        with factory() as session, session.begin():
            facility_id = session.scalars(select(Badge.facility_id).where(Badge.dev_eui == "ff00000000000043")).one()
            origin = session.execute(select(Facility.origin_lat, Facility.origin_lon)
                                     .where(Facility.id == facility_id)).one()
            session.execute(update(Facility).where(Facility.id == facility_id)
                            .values(origin_lat=None, origin_lon=None))
        with factory() as holder, holder.begin():
            holder.scalars(select(Badge).where(Badge.dev_eui == "ff00000000000043").with_for_update()).one()
            with ThreadPoolExecutor(1) as pool:
                future = pool.submit(pipeline.ingest, items[later])
                time.sleep(0.5)
                assert not future.done()  # its lock query runs, with the origin still NULL
                holder.execute(update(Facility).where(Facility.id == facility_id)
                               .values(origin_lat=origin.origin_lat, origin_lon=origin.origin_lon))
                holder.commit()
                outcome = future.result(timeout=20)
        assert outcome.status == "processed"
        assert len(outcome.points) > 0
