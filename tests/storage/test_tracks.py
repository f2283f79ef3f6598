"""Reading tracks back: range trimming at chunk boundaries, streaming, positions at an instant."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest
from sqlalchemy import select, update

from app.db.models import Badge, Facility
from app.tracks.reads import iter_track, positions_at, read_track
from tests.storage.helpers import START_S, ingest_all, messages, pipeline_for, walk


def _dt(time_s: float) -> datetime:
    return datetime.fromtimestamp(time_s, tz=UTC)


def test_read_track_returns_exactly_the_points_in_range(database_url: str) -> None:
    sim = walk(10, 900.0)
    items = messages(sim, "bb00000000000001")
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        outcomes = [pipeline.ingest(message) for message in items]
        everything = np.concatenate([o.points.time_s for o in outcomes])
        lat = np.concatenate([o.points.lat_deg for o in outcomes])
        with factory() as session:
            badge_id = session.scalars(select(Badge.id)).one()
            whole = read_track(session, badge_id, _dt(START_S - 10), _dt(START_S + 2000))
            np.testing.assert_array_equal(whole.time_s, everything)
            np.testing.assert_array_equal(whole.lat_deg, lat)
            assert whole.heading_deg.dtype == np.float32 and whole.accuracy_m.dtype == np.float32
            assert np.all(np.diff(whole.time_s) >= 0)
            # Boundaries inside chunks, on chunk edges and on a point: [start, end) exactly.
            edge = sim.uplinks[60].t0
            for start_s, end_s in [(START_S + 100.25, START_S + 433.7), (edge, edge + 61.0),
                                   (float(everything[500]), float(everything[900]))]:
                part = read_track(session, badge_id, _dt(start_s), _dt(end_s))
                # datetimes carry microseconds: compare against the same rounding
                lo, hi = _dt(start_s).timestamp(), _dt(end_s).timestamp()
                expected = everything[(everything >= lo) & (everything < hi)]
                np.testing.assert_array_equal(part.time_s, expected)
                assert len(expected) > 0
            chunks = list(iter_track(session, badge_id, _dt(START_S), _dt(START_S + 600)))
            assert len(chunks) > 10  # streamed per chunk, not one blob
            assert len(read_track(session, badge_id, _dt(START_S + 5000), _dt(START_S + 6000))) == 0
            assert len(read_track(session, badge_id, _dt(START_S + 600), _dt(START_S + 100))) == 0


def test_positions_at_an_instant_and_in_a_box(database_url: str) -> None:
    walks = {f"cc0000000000000{i}": walk(20 + i, 600.0) for i in range(3)}
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        outcomes = {dev: [pipeline.ingest(m) for m in messages(sim, dev)] for dev, sim in walks.items()}
        at_s = START_S + 400.0
        expected = {}
        for dev, results in outcomes.items():
            times = np.concatenate([o.points.time_s for o in results])
            lats = np.concatenate([o.points.lat_deg for o in results])
            lons = np.concatenate([o.points.lon_deg for o in results])
            index = int(np.searchsorted(times, at_s, side="right")) - 1
            expected[dev] = (times[index], lats[index], lons[index])
        with factory() as session:
            facility_id = session.scalars(select(Facility.id)).one()
            found = positions_at(session, facility_id, _dt(at_s), None)
            assert [p.dev_eui for p in found] == sorted(walks)
            for position in found:
                time_s, lat, lon = expected[position.dev_eui]
                assert position.time.timestamp() == pytest.approx(time_s, abs=1e-6)
                assert (position.lat, position.lon) == (lat, lon)
            # A box around one badge only.
            one = found[1]
            box = (one.lon - 1e-6, one.lat - 1e-6, one.lon + 1e-6, one.lat + 1e-6)
            assert [p.dev_eui for p in positions_at(session, facility_id, _dt(at_s), box)] == [one.dev_eui]
            assert [p.dev_eui for p in positions_at(session, None, _dt(at_s), box)] == [one.dev_eui]
            # Latest: from the badge rows.
            latest = positions_at(session, facility_id, None, None)
            assert [p.time for p in latest] == [
                session.scalars(select(Badge.position_time).where(Badge.dev_eui == dev)).one() for dev in sorted(walks)]
            # Before anything happened, or long after the badges went silent: nobody.
            assert positions_at(session, facility_id, _dt(START_S - 60), None) == []
            session.execute(update(Facility).values(offline_timeout_s=300))
            assert positions_at(session, facility_id, _dt(START_S + 600 + 400), None) == []
            assert len(positions_at(session, facility_id, _dt(START_S + 600 + 200), None)) == 3
            assert positions_at(session, facility_id + 100, _dt(at_s), None) == []


def test_facility_scoping_of_positions(database_url: str) -> None:
    with pipeline_for(database_url, BADGETRACK_APPLICATIONS="site-b=Site B") as (pipeline, factory, _engine):
        ingest_all(pipeline, messages(walk(30, 200.0), "dd00000000000001", application_id="site-a"))
        ingest_all(pipeline, messages(walk(31, 200.0), "dd00000000000002", application_id="site-b"))
        with factory() as session:
            ids = dict(session.execute(select(Facility.name, Facility.id)).all())
            assert set(ids) == {"default", "Site B"}
            at = _dt(START_S + 150)
            assert [p.dev_eui for p in positions_at(session, ids["Site B"], at, None)] == ["dd00000000000002"]
            assert [p.dev_eui for p in positions_at(session, ids["default"], at, None)] == ["dd00000000000001"]
            assert len(positions_at(session, None, at, None)) == 2


def test_smoothed_track_replays_the_archive_from_a_checkpoint(database_url: str) -> None:
    from app.tracks.reads import smoothed_track
    from fusion.smoother import smooth
    from tests.storage.helpers import FRAME

    sim = walk(12, 900.0)
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        ingest_all(pipeline, messages(sim, "bb00000000000002"))
        with factory() as session:
            badge_id = session.scalars(select(Badge.id)).one()
            # From before the first uplink: the whole archive from a fresh filter.
            whole = smoothed_track(session, badge_id, _dt(START_S - 10), _dt(START_S + 2000), FRAME)
            expected = smooth(None, sim.uplinks, FRAME)
            np.testing.assert_array_equal(whole.time_s, expected.time_s)
            lat, lon = FRAME.to_geodetic(expected.north_m, expected.east_m)
            np.testing.assert_array_equal(whole.lat_deg, lat)
            np.testing.assert_array_equal(whole.lon_deg, lon)
            # A window in the middle starts at a stored checkpoint: same timestamps as the
            # real-time track there, positions close to it, only the window's points.
            start_s, end_s = sim.uplinks[-40].t0 + 0.5, sim.uplinks[-20].end_s
            part = smoothed_track(session, badge_id, _dt(start_s), _dt(end_s), FRAME)
            realtime = read_track(session, badge_id, _dt(start_s), _dt(end_s))
            assert len(part) > 50
            np.testing.assert_array_equal(part.time_s, realtime.time_s)
            north, east = FRAME.to_ned(part.lat_deg, part.lon_deg)
            north_rt, east_rt = FRAME.to_ned(realtime.lat_deg, realtime.lon_deg)
            assert float(np.max(np.hypot(north - north_rt, east - east_rt))) < 30.0
            assert len(smoothed_track(session, badge_id, _dt(end_s), _dt(start_s), FRAME)) == 0
