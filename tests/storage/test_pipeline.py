"""The ingest pipeline on both backends: raw archive, idempotency, ordering, sanity checks."""

from __future__ import annotations

import random
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.db import partitions
from app.db.models import Badge, NetworkEventRecord, TrackChunk, Uplink
from app.pipeline.ingest import dedup_key
from fusion.uplink import Segment
from fusion.uplink import Uplink as FusionUplink
from ingest.codec import encode_uplink
from ingest.messages import NetworkEvent
from tests.storage.helpers import (
    START_S,
    badge_row,
    ingest_all,
    later,
    messages,
    pipeline_for,
    shuffle_locally,
    stored_chunks,
    uplink_message,
    walk,
)

DEV = "70b3d57ed0000001"


def _uplink_rows(factory: sessionmaker[Session], dev_eui: str) -> list[Uplink]:
    with factory() as session:
        badge = session.scalars(select(Badge).where(Badge.dev_eui == dev_eui)).one()
        return list(session.scalars(select(Uplink).where(Uplink.badge_id == badge.id).order_by(Uplink.id)))


def test_undecodable_payload_is_stored_raw_with_its_error(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        message = uplink_message(DEV, b"\x21\x00\x01", f_cnt=7)
        outcome = pipeline.ingest(message)
        assert outcome.status == "decode_error"
        assert outcome.error and outcome.uplink_id is not None
        [row] = _uplink_rows(factory, DEV)
        assert (row.status, row.payload, row.f_cnt, row.error) == ("decode_error", b"\x21\x00\x01", 7, outcome.error)
        assert row.raw == message.raw
        assert row.day == message.received_at.date()
        assert badge_row(factory, DEV).last_uplink_at == message.received_at
        # A retry of the same bad frame is recognised as such.
        assert pipeline.ingest(message).status == "duplicate"
        assert len(_uplink_rows(factory, DEV)) == 1


def test_other_ports_and_empty_payloads_are_archived_and_ignored(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert pipeline.ingest(uplink_message(DEV, b"\x01\x02", f_port=2, f_cnt=1)).status == "ignored"
        assert pipeline.ingest(uplink_message(DEV, b"", f_port=None, f_cnt=2)).status == "ignored"
        assert [row.status for row in _uplink_rows(factory, DEV)] == ["ignored", "ignored"]


def test_t0_far_from_reception_is_a_decode_error_without_absurd_partitions(database_url: str) -> None:
    sim = walk(0, 120.0, start_s=0 + 86400 * 400)  # 1971: a badge whose clock was never set
    message = messages(sim, DEV)[0]
    message = uplink_message(DEV, message.payload, received_at=datetime.fromtimestamp(START_S, tz=UTC))
    with pipeline_for(database_url) as (pipeline, factory, engine):
        outcome = pipeline.ingest(message)
        assert outcome.status == "decode_error"
        assert "far from reception time" in (outcome.error or "")
        [row] = _uplink_rows(factory, DEV)
        assert row.day == message.received_at.date()
        if engine.dialect.name == "postgresql":
            with engine.connect() as connection:
                days = set(partitions.existing_partitions(connection, "uplinks"))
            assert all(day.year >= 2026 for day in days)


def test_duplicates_are_processed_once(database_url: str) -> None:
    sim = walk(1, 300.0)
    items = messages(sim, DEV)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, items)) == {"processed"}
        before = stored_chunks(factory, DEV)
        state_before = badge_row(factory, DEV).filter_state
        again = ingest_all(pipeline, random.Random(3).sample(items, len(items)))
        assert set(again) == {"duplicate"}
        assert stored_chunks(factory, DEV) == before
        assert badge_row(factory, DEV).filter_state == state_before
        assert len(_uplink_rows(factory, DEV)) == len(items)


def test_missing_frame_counter_equals_zero(database_url: str) -> None:
    payload = encode_uplink(walk(2, 60.0).uplinks[0])
    with pipeline_for(database_url) as (pipeline, _factory, _engine):
        received = datetime.fromtimestamp(START_S + 5, tz=UTC)
        first = pipeline.ingest(uplink_message(DEV, payload, f_cnt=None, received_at=received))
        second = pipeline.ingest(uplink_message(DEV, payload, f_cnt=0, received_at=received))
        assert (first.status, second.status) == ("processed", "duplicate")
        assert second.uplink_id == first.uplink_id
    assert dedup_key(DEV, None, payload) == dedup_key(DEV, 0, payload) != dedup_key(DEV, 1, payload)


def test_frame_counter_reset_after_rejoin_is_processed(database_url: str) -> None:
    first = messages(walk(3, 300.0), DEV, first_f_cnt=0)
    # The badge re-joins: its counter restarts at 0, its payloads (t0) are new.
    second = messages(walk(4, 300.0, start_s=START_S + 600), DEV, first_f_cnt=0)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, first)) == {"processed"}
        assert set(ingest_all(pipeline, second)) == {"processed"}
        assert len(stored_chunks(factory, DEV)) == len(first) + len(second)


def test_shuffled_deliveries_equal_in_order_bit_for_bit(database_url: str) -> None:
    """Local reordering plus a few uplinks held back for an hour: the stored track (every chunk's
    packed arrays and checkpoint) and the badge state equal those of in-order processing."""
    sim = walk(5, 4500.0)
    in_order = messages(sim, "aa00000000000001")
    shuffled_source = messages(sim, "aa00000000000002")
    held_back_index = [150, 151, 170]  # around 45-55 min of the walk, delivered at its end
    held = [later(shuffled_source[i], 3600.0) for i in held_back_index]
    rest = [m for i, m in enumerate(shuffled_source) if i not in held_back_index]
    delivery = shuffle_locally(rest, 6, seed=5) + held
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, in_order)) == {"processed"}
        outcomes = [pipeline.ingest(message) for message in delivery]
        assert {o.status for o in outcomes} == {"processed"}
        assert sum(o.replayed for o in outcomes) >= len(held)
        reference = stored_chunks(factory, "aa00000000000001")
        replayed = stored_chunks(factory, "aa00000000000002")
        assert len(reference) == len(in_order)
        assert replayed == reference
        a, b = badge_row(factory, "aa00000000000001"), badge_row(factory, "aa00000000000002")
        assert (a.filter_state, a.filter_time_s, a.filter_t0) == (b.filter_state, b.filter_time_s, b.filter_t0)
        assert (a.position_lat, a.position_lon, a.position_time) == (b.position_lat, b.position_lon, b.position_time)
        # The replay returns the late uplink's own recomputed points.
        last = outcomes[-1]
        assert last.replayed and len(last.points) > 0
        assert sim.uplinks[170].t0 <= last.points.time_s[0] <= sim.uplinks[170].end_s


def test_uplink_older_than_the_replay_window_is_archived_as_late(database_url: str) -> None:
    sim = walk(6, 1200.0)
    items = messages(sim, DEV)
    old = items[130]
    assert sim.uplinks[-1].end_s - sim.uplinks[130].t0 > 600
    with pipeline_for(database_url, BADGETRACK_REPLAY_WINDOW_S=600.0) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, items[:130] + items[131:])) == {"processed"}
        chunks = stored_chunks(factory, DEV)
        outcome = pipeline.ingest(later(old, 1200.0))
        assert outcome.status == "late"
        assert outcome.decoded == sim.uplinks[130]
        assert stored_chunks(factory, DEV) == chunks
        statuses = [row.status for row in _uplink_rows(factory, DEV)]
        assert statuses.count("late") == 1 and statuses.count("processed") == len(items) - 1


def test_badge_row_follows_the_newest_uplink(database_url: str) -> None:
    sim = walk(7, 600.0)
    items = messages(sim, DEV)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        outcomes = [pipeline.ingest(m) for m in items]
        badge = badge_row(factory, DEV)
        last_with_points = next(o for o in reversed(outcomes) if len(o.points))
        assert badge.position_time == datetime.fromtimestamp(float(last_with_points.points.time_s[-1]), tz=UTC)
        assert badge.position_lat == pytest.approx(float(last_with_points.points.lat_deg[-1]))
        assert badge.filter_time_s == sim.uplinks[-1].end_s
        assert badge.last_uplink_at == items[-1].received_at
        fixes = [u.fix_time_s for u in sim.uplinks if u.fix is not None]
        assert badge.last_fix_at == datetime.fromtimestamp(max(fixes), tz=UTC)
        statuses = [u.status for u in sim.uplinks if u.status is not None]
        if statuses:
            assert badge.firmware == statuses[-1].firmware
        assert badge.filter_summary and badge.filter_summary["steps"] > 0
        with factory() as session:
            chunk_points = session.scalar(select(func.sum(TrackChunk.n_points)))
        assert chunk_points == sum(len(o.points) for o in outcomes)


def test_network_events_are_recorded_and_status_updates_battery(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        pipeline.ingest(messages(walk(8, 60.0), DEV)[0])
        event = NetworkEvent(network="chirpstack", event="status", dev_eui=DEV, application_id="badges-app",
                             received_at=datetime.now(UTC), raw={"batteryLevel": 55.0}, battery_pct=55)
        outcome = pipeline.ingest(event)
        assert outcome.status == "event"
        assert badge_row(factory, DEV).battery_pct == 55
        unknown = NetworkEvent(network="ttn", event="join_accept", dev_eui="ffffffffffffffff", application_id=None,
                               received_at=datetime.now(UTC), raw={"join_accept": {}})
        assert pipeline.ingest(unknown).status == "event"
        with factory() as session:
            events = session.scalars(select(NetworkEventRecord).order_by(NetworkEventRecord.id)).all()
            assert [e.event for e in events] == ["status", "join_accept"]
            assert events[1].facility_id is not None  # the default facility
            assert session.scalar(select(func.count()).select_from(Badge)) == 1  # events create no badge


def test_long_uplinks_are_split_into_chunks_of_at_most_an_hour(database_url: str) -> None:
    from fusion.uplink import Segment
    from fusion.uplink import Uplink as Record

    sim = walk(9, 200.0)
    last = sim.uplinks[-1]
    t0 = int(last.end_s) + 1
    # Standing for 3 h in 6553.5 s segments, then walking a few steps.
    standing = Record(t0=t0, segments=(Segment(0, 6553.5, 0.0, 0.5), Segment(0, 4000.0, 0.0, -0.3),
                                       Segment(12, 7.0, 3.2, 1.0)))
    items = messages(sim, DEV)
    long_message = uplink_message(DEV, encode_uplink(standing), f_cnt=999,
                                  received_at=datetime.fromtimestamp(standing.end_s + 2, tz=UTC))
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        ingest_all(pipeline, items)
        outcome = pipeline.ingest(long_message)
        assert outcome.status == "processed"
        with factory() as session:
            rows = session.execute(
                select(TrackChunk.t_start, TrackChunk.t_end, TrackChunk.n_points, TrackChunk.state_after)
                .where(TrackChunk.uplink_id == outcome.uplink_id).order_by(TrackChunk.t_start)).all()
        assert len(rows) >= 2
        assert all(end - start <= timedelta(hours=1) for start, end, _n, _s in rows)
        assert sum(n for _s, _e, n, _st in rows) == len(outcome.points)
        assert [bool(state) for *_rest, state in rows] == [False] * (len(rows) - 1) + [True]


def test_t0_a_day_ahead_of_reception_is_refused(database_url: str) -> None:
    payload = encode_uplink(walk(13, 60.0, start_s=START_S + 2 * 86400).uplinks[0])
    with pipeline_for(database_url) as (pipeline, _factory, _engine):
        outcome = pipeline.ingest(uplink_message(DEV, payload, received_at=datetime.fromtimestamp(START_S, tz=UTC)))
        assert outcome.status == "decode_error" and "far from reception time" in (outcome.error or "")


def test_replay_survives_a_stored_payload_that_no_longer_decodes(database_url: str) -> None:
    sim = walk(14, 400.0)
    items = messages(sim, DEV)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        ingest_all(pipeline, items[:100] + items[101:])
        with factory() as session, session.begin():
            victim = session.scalars(select(Uplink).where(Uplink.t0 == sim.uplinks[110].t0)).first()
            assert victim is not None
            victim.payload = b"\x10\x00"  # as if the codec had become stricter
        outcome = pipeline.ingest(later(items[100], 600.0))
        assert outcome.status == "processed" and outcome.replayed
        with factory() as session:
            refreshed = session.get(Uplink, (victim.id, victim.day))
            assert refreshed is not None and refreshed.status == "decode_error" and refreshed.error
        assert len(stored_chunks(factory, DEV)) == len(items) - 1


def _stored_position(factory: sessionmaker[Session], dev_eui: str) -> tuple[object, ...]:
    badge = badge_row(factory, dev_eui)
    return (badge.position_time, badge.position_lat, badge.position_lon, badge.position_accuracy_m,
            badge.position_heading_deg)


def test_replay_reports_the_badges_new_newest_point_for_the_live_stream(database_url: str) -> None:
    """A replayed late uplink carries the badge's recomputed newest point (``newest``), equal in
    stored form to the badge row after the commit; compared with that row again it is 'unchanged'
    (the stored-form comparison is exact on both backends, so an unchanged replay stays silent)."""
    from app.pipeline.ingest import _changed_newest
    from app.pipeline.replay import position_values

    sim = walk(15, 600.0)
    items = messages(sim, DEV)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, items[:5] + items[6:])) == {"processed"}
        shown = _stored_position(factory, DEV)
        outcome = pipeline.ingest(later(items[5], 300.0))
        assert outcome.status == "processed" and outcome.replayed
        assert outcome.newest is not None and len(outcome.newest) == 1
        after = _stored_position(factory, DEV)
        assert after != shown
        assert tuple(position_values(outcome.newest).values()) == after
        assert _changed_newest(after, outcome.newest) is None


def test_replay_before_the_first_fix_has_no_newest_point(database_url: str) -> None:
    """Uplinks without any fix make no track: replaying one of them has nothing to publish."""
    segments = (Segment(20, 15.0, 6.0, 0.5), Segment(0, 15.0, 0.0, 0.0))
    uplinks = [FusionUplink(t0=START_S + 30 * index, segments=segments) for index in range(3)]
    items = [uplink_message(DEV, encode_uplink(uplink), f_cnt=index,
                            received_at=datetime.fromtimestamp(uplink.end_s + 3.0, tz=UTC))
             for index, uplink in enumerate(uplinks)]
    with pipeline_for(database_url) as (pipeline, _factory, _engine):
        assert ingest_all(pipeline, [items[0], items[2]]) == ["processed", "processed"]
        outcome = pipeline.ingest(items[1])
        assert outcome.status == "processed" and outcome.replayed and outcome.newest is None


def test_an_uplink_ending_in_the_future_is_a_decode_error_and_does_not_move_the_badge(database_url: str) -> None:
    """255 segments of 6553.5 s (19 days) from a plausible t0, and a fix 6553.5 s after it, are
    protocol-valid; both end far after their reception. Archived raw as decode errors, the badge
    stays where it was, and the genuine uplinks that follow are processed as usual."""
    from fusion.uplink import Fix

    sim = walk(14, 900.0)
    items = messages(sim, DEV)
    half = len(items) // 2
    resume_s = int(sim.uplinks[half - 1].end_s)
    reception = datetime.fromtimestamp(resume_s + 20, tz=UTC)
    nineteen_days = FusionUplink(t0=resume_s, segments=(Segment(0, 6553.5, 0.0, 0.0),) * 255)
    late_fix = FusionUplink(t0=resume_s, segments=(Segment(2, 1.0, 3.0, 0.0),),
                            fix=Fix(offset_s=6553.5, lat=-27.6, lon=-48.5, alt_m=5, hacc_m=3.0, course_deg=None,
                                    cacc_deg=None))
    forged = [uplink_message(DEV, encode_uplink(uplink), f_cnt=9000 + index, received_at=reception)
              for index, uplink in enumerate((nineteen_days, late_fix))]
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, items[:half])) == {"processed"}
        before = badge_row(factory, DEV)
        for message in forged:
            outcome = pipeline.ingest(message)
            assert outcome.status == "decode_error", outcome
            assert "far from reception time" in (outcome.error or "") and "ahead" in (outcome.error or "")
        after = badge_row(factory, DEV)
        assert (after.filter_time_s, after.position_time) == (before.filter_time_s, before.position_time)
        assert set(ingest_all(pipeline, items[half:])) == {"processed"}
        badge = badge_row(factory, DEV)
        assert badge.filter_time_s == sim.uplinks[-1].end_s
        rows = _uplink_rows(factory, DEV)
        assert [row.status for row in rows if row.f_cnt is not None and row.f_cnt >= 9000] == ["decode_error"] * 2
        assert {bytes(row.payload) for row in rows} >= {message.payload for message in forged}  # raw kept
