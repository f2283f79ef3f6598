"""The alert engine through the real pipeline on both databases: geofence transitions of
simulated walks (crossing, and following a boundary), panic, low battery, offline (the checker's
claim, re-arming, back online), duplicates and replays, retention of alerts."""

from __future__ import annotations

import dataclasses
import time
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.fences import Fence, FenceSet
from app.alerts.geometry import parse_polygon
from app.alerts.offline import check_offline
from app.db.models import Alert, Badge, BadgeGeofenceState, Facility, Geofence
from app.tracks.reads import read_track
from app.tracks.retention import purge_expired
from fusion.uplink import Fix, Segment, Status, Uplink
from ingest.codec import encode_uplink
from ingest.messages import NetworkEvent
from tests.alert_walks import box, straight_walk
from tests.storage.helpers import FRAME, ORIGIN, START_S, later, messages, pipeline_for, uplink_message

DEV = "00aa00aa00aa0001"


def add_fence(factory: sessionmaker[Session], kind: str, geometry: dict[str, Any], name: str = "zone") -> int:
    """A geofence of the badge's (default) facility, the way the API writes one (version bump)."""
    with factory() as session:
        facility = session.scalars(select(Facility).order_by(Facility.id)).first()
        assert facility is not None
        now = datetime.now(UTC)
        fence = Geofence(facility_id=facility.id, name=name, kind=kind, geometry=geometry,
                         created_at=now, updated_at=now)
        session.add(fence)
        session.execute(update(Facility).where(Facility.id == facility.id)
                        .values(geofence_version=Facility.geofence_version + 1))
        session.commit()
        return fence.id


def alerts(factory: sessionmaker[Session], type_prefix: str = "") -> list[Alert]:
    with factory() as session:
        rows = session.scalars(select(Alert).order_by(Alert.id)).all()
        return [row for row in rows if row.type.startswith(type_prefix)]


def first_uplink(pipeline: Any) -> None:
    """Creates the default facility (with its origin) by one uplink of another badge."""
    fix = Fix(offset_s=1.0, lat=ORIGIN[0], lon=ORIGIN[1], alt_m=10, hacc_m=3.0, course_deg=None, cacc_deg=None)
    uplink = Uplink(t0=START_S - 3600, segments=(Segment(0, 10.0, 0.0, 0.0),), fix=fix)
    assert pipeline.ingest(uplink_message("00aa00aa00aa00ff", encode_uplink(uplink))).status == "processed"


# Restricted zone 60..120 m north of the origin, 60 m wide; the walk goes straight through it.
RESTRICTED_BOX = ((60.0, 120.0), (-30.0, 30.0))


def crossing(seed: int = 3) -> Any:
    return straight_walk(FRAME, start=(0.0, 0.0), legs=[(200.0, 0.0)], seed=seed, start_time_s=START_S,
                         duration_s=300.0)


def test_polygon_depth_matches_the_local_frame() -> None:
    polygon = parse_polygon(box(FRAME, *RESTRICTED_BOX))
    lat, lon = FRAME.to_geodetic(np.array([90.0, 61.0, 59.0, 0.0]), np.array([0.0, 0.0, 0.0, 0.0]))
    depth = polygon.depth_m(lat, lon)
    np.testing.assert_allclose(depth, [30.0, 1.0, -1.0, -60.0], atol=0.05)


def test_fence_bounds_prefilter_never_misses_a_point_inside() -> None:
    """The engine skips depth_m for a zone none of whose bounds hold a point: every point with
    depth > 0 (a tilted, concave zone with a hole) must be within the bounds, and a batch of
    points all far away must not be."""
    outer = [(0.0, 0.0), (80.0, 30.0), (40.0, 60.0), (100.0, 120.0), (-10.0, 90.0), (0.0, 0.0)]
    hole = [(30.0, 50.0), (35.0, 70.0), (25.0, 70.0), (30.0, 50.0)]

    def ring(points: list[tuple[float, float]]) -> list[list[float]]:
        lat, lon = FRAME.to_geodetic(np.array([p[0] for p in points]), np.array([p[1] for p in points]))
        return [[float(a), float(b)] for a, b in zip(lon, lat)]

    polygon = parse_polygon({"type": "Polygon", "coordinates": [ring(outer), ring(hole)]})
    fence_set = FenceSet.of((Fence(1, "tilted", "restricted", polygon),))
    rng = np.random.default_rng(5)
    north, east = rng.uniform(-30.0, 130.0, 20_000), rng.uniform(-30.0, 150.0, 20_000)
    lat, lon = FRAME.to_geodetic(north, east)
    inside = polygon.depth_m(lat, lon) > 0.0
    assert 1_000 < inside.sum() < 19_000
    for k in np.flatnonzero(inside)[:2_000]:
        assert fence_set.any_in_bounds(lat[k:k + 1], lon[k:k + 1])[0]
    far_lat, far_lon = FRAME.to_geodetic(north[:50] + 500.0, east[:50])
    assert not fence_set.any_in_bounds(far_lat, far_lon)[0]


def test_a_walk_through_a_restricted_zone_enters_once_and_exits_once(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        first_uplink(pipeline)
        fence = add_fence(factory, "restricted", box(FRAME, *RESTRICTED_BOX))
        walk = crossing()
        outcomes = [pipeline.ingest(message) for message in messages(walk, DEV)]
        raised = [alert for outcome in outcomes for alert in outcome.alerts]
        stored = alerts(factory, "geofence")
        assert [(a.type, a.geofence_id) for a in stored] == [("geofence_enter", fence), ("geofence_exit", fence)]
        assert [r.alert.id for r in raised] == [a.id for a in stored]
        enter, leave = stored
        assert enter.details["alarm"] is True and leave.details["alarm"] is False
        assert raised[0].downlink_code == 1 and raised[1].downlink_code is None
        # The entry is the first track point inside (badge time), where the wearer really crossed.
        truth_t = float(np.interp(60.0, walk.truth.north_m, walk.truth.time_s))
        assert abs(enter.time.timestamp() - truth_t) < 15.0, (enter.time, truth_t)
        assert enter.details["depth_m"] > 0.0
        with factory() as session:
            state = session.get(BadgeGeofenceState, (outcomes[-1].badge_id, fence))
            assert state is not None and state.inside is False


def test_a_walk_along_the_boundary_raises_a_bounded_number_of_alerts(database_url: str) -> None:
    """Eight minutes on the western edge of a zone: the position jitters across the boundary at
    every other point (16 sign changes of the depth along the stored track with this seed), the
    hysteresis keeps it to a couple of alerts (1: the entry; the position never clears the edge by
    its accuracy radius again)."""
    with pipeline_for(database_url) as (pipeline, factory, _):
        first_uplink(pipeline)
        add_fence(factory, "restricted", box(FRAME, (-200.0, 200.0), (0.0, 200.0)))
        walk = straight_walk(FRAME, start=(-150.0, 0.0), legs=[(150.0, 0.0), (-150.0, 0.0), (150.0, 0.0)], seed=5,
                             start_time_s=START_S, duration_s=480.0)
        for message in messages(walk, DEV):
            pipeline.ingest(message)
        raised = alerts(factory, "geofence")
        with factory() as session:
            badge = session.scalars(select(Badge).where(Badge.dev_eui == DEV)).one()
            track = read_track(session, badge.id, datetime.fromtimestamp(START_S - 10, UTC),
                               datetime.fromtimestamp(START_S + 600, UTC))
        depth = parse_polygon(box(FRAME, (-200.0, 200.0), (0.0, 200.0))).depth_m(track.lat_deg, track.lon_deg)
        naive = int(np.count_nonzero(np.diff(depth > 0)))  # what alerting on every crossing would raise
        assert naive >= 10, naive  # the walk really does jitter across the edge
        assert 1 <= len(raised) <= 4, [(a.type, a.time) for a in raised]


def test_duplicates_and_a_replayed_late_uplink_raise_nothing_more(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        first_uplink(pipeline)
        add_fence(factory, "restricted", box(FRAME, *RESTRICTED_BOX))
        items = messages(crossing(), DEV)
        held = items[-3]  # after the exit: arrives last, replayed into the past
        for message in items:
            if message is not held:
                pipeline.ingest(message)
        before = [(a.id, a.type) for a in alerts(factory)]
        late = pipeline.ingest(dataclasses.replace(held, received_at=held.received_at + timedelta(seconds=200)))
        assert late.status == "processed" and late.replayed and late.alerts == ()
        for message in items:  # every message again: all duplicates
            outcome = pipeline.ingest(message)
            assert outcome.status == "duplicate" and outcome.alerts == ()
        assert [(a.id, a.type) for a in alerts(factory)] == before
        assert [t for _, t in before if t.startswith("geofence")] == ["geofence_enter", "geofence_exit"]


def _held_over(items: list[Any], walk: Any, start_s: float, end_s: float) -> list[Any]:
    """The messages whose uplinks overlap the badge-time interval [start_s, end_s]."""
    return [m for m, u in zip(items, walk.uplinks) if u.t0 <= end_s and u.end_s >= start_s]


def test_an_excursion_known_only_from_late_uplinks_is_reported_late(database_url: str) -> None:
    """Every uplink of the wearer's time inside a restricted zone is lost, then delivered late (a
    gateway's backhaul down): in order, the track jumps over the zone and nothing is raised; the
    late uplinks reveal the excursion, which is reported once (entry and exit, ``details.late``,
    badge times where the replayed track crossed; no downlink: it is over)."""
    with pipeline_for(database_url) as (pipeline, factory, _):
        first_uplink(pipeline)
        fence = add_fence(factory, "restricted", box(FRAME, *RESTRICTED_BOX))
        walk = crossing()
        items = messages(walk, DEV)
        enter_t = float(np.interp(60.0, walk.truth.north_m, walk.truth.time_s))
        exit_t = float(np.interp(120.0, walk.truth.north_m, walk.truth.time_s))
        held = _held_over(items, walk, enter_t - 5.0, exit_t + 5.0)
        assert 2 <= len(held) < len(items) - 3
        for message in items:
            if message not in held:
                assert pipeline.ingest(message).alerts == ()
        assert alerts(factory, "geofence") == []  # the zone fell in the gap
        raised = []
        for message in held:
            outcome = pipeline.ingest(later(message, 300.0))
            assert outcome.status == "processed" and outcome.replayed
            raised.extend(outcome.alerts)
        stored = alerts(factory, "geofence")
        assert [(a.type, a.geofence_id) for a in stored] == [("geofence_enter", fence), ("geofence_exit", fence)]
        assert [r.alert.id for r in raised] == [a.id for a in stored]
        assert all(r.downlink_code is None for r in raised)
        enter, leave = stored
        assert enter.details["late"] is True and leave.details["late"] is True
        assert enter.details["alarm"] is True and leave.details["alarm"] is False
        assert abs(enter.time.timestamp() - enter_t) < 15.0 and abs(leave.time.timestamp() - exit_t) < 25.0
        with factory() as session:
            state = session.get(BadgeGeofenceState, (raised[0].badge_id, fence))
            assert state is not None and state.inside is False
        for message in held:  # delivered once more: duplicates, nothing raised twice
            assert pipeline.ingest(later(message, 400.0)).status == "duplicate"
        assert len(alerts(factory, "geofence")) == 2


@pytest.mark.parametrize("north_m", [60.0, 90.0], ids=["entry", "middle"])
def test_a_late_uplink_of_an_excursion_already_reported_raises_nothing(database_url: str, north_m: float) -> None:
    """One uplink of the excursion arrives late. Its entry (``north_m`` 60) was lost in order, so
    the entry was raised at the first point after the gap; the replayed track now crosses earlier,
    inside the late uplink: the same crossing, not a second one. Or it is the middle (90 m) of an
    excursion raised in order."""
    with pipeline_for(database_url) as (pipeline, factory, _):
        first_uplink(pipeline)
        add_fence(factory, "restricted", box(FRAME, *RESTRICTED_BOX))
        walk = crossing()
        items = messages(walk, DEV)
        at_t = float(np.interp(north_m, walk.truth.north_m, walk.truth.time_s))
        held = _held_over(items, walk, at_t, at_t)
        assert len(held) == 1
        for message in items:
            if message not in held:
                pipeline.ingest(message)
        before = [(a.id, a.type, a.time) for a in alerts(factory, "geofence")]
        assert [t for _, t, _ in before] == ["geofence_enter", "geofence_exit"]
        if north_m == 60.0:  # raised after the gap, where the late uplink ends
            assert before[0][2].timestamp() >= held[0].received_at.timestamp() - 3.5
        late = pipeline.ingest(later(held[0], 300.0))
        assert late.replayed and late.alerts == ()
        assert [(a.id, a.type, a.time) for a in alerts(factory, "geofence")] == before


def test_a_badge_first_seen_outside_the_permitted_area_is_reported(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        first_uplink(pipeline)
        fence = add_fence(factory, "permitted", box(FRAME, (100.0, 300.0), (-100.0, 100.0)))
        walk = straight_walk(FRAME, start=(0.0, 0.0), legs=[(200.0, 0.0), (0.0, 0.0)], seed=7,
                             start_time_s=START_S, duration_s=420.0)
        outcomes = [pipeline.ingest(message) for message in messages(walk, DEV)]
        kinds = [(a.type, a.details["alarm"], a.details["initial"]) for a in alerts(factory, "geofence")]
        # Outside at first (alarm, initial), walks in (all clear), walks out again (alarm).
        assert kinds == [
            ("geofence_exit", True, True), ("geofence_enter", False, False), ("geofence_exit", True, False)
        ]
        codes = [r.downlink_code for o in outcomes for r in o.alerts]
        assert codes == [2, None, 2]
        assert {a.geofence_id for a in alerts(factory, "geofence")} == {fence}


def _uplink(t0: int, *, panic: bool = False, battery: int | None = None, lat: float = ORIGIN[0]) -> Uplink:
    fix = Fix(offset_s=1.0, lat=lat, lon=ORIGIN[1], alt_m=10, hacc_m=3.0, course_deg=None, cacc_deg=None)
    status = Status(battery_pct=battery, firmware=3, temperature_c=21) if battery is not None else None
    return Uplink(t0=t0, segments=(Segment(10, 15.0, 6.0, 0.0), Segment(0, 15.0, 0.0, 0.0)), fix=fix,
                  status=status, panic=panic)


def _deliver(pipeline: Any, uplinks: list[Uplink], first_f_cnt: int = 0) -> list[Any]:
    return [pipeline.ingest(uplink_message(DEV, encode_uplink(uplink), f_cnt=first_f_cnt + i,
                                           received_at=datetime.fromtimestamp(uplink.end_s + 2, UTC)))
            for i, uplink in enumerate(uplinks)]


def test_panic_raises_one_alert_per_press_with_the_latest_position(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        uplinks = [_uplink(START_S), _uplink(START_S + 30, panic=True), _uplink(START_S + 60)]
        outcomes = _deliver(pipeline, uplinks)
        again = pipeline.ingest(uplink_message(DEV, encode_uplink(uplinks[1]), f_cnt=1,
                                               received_at=datetime.fromtimestamp(START_S + 95, UTC)))
        assert again.status == "duplicate" and again.alerts == ()
        panics = alerts(factory, "panic")
        assert len(panics) == 1 and [len(o.alerts) for o in outcomes] == [0, 1, 0]
        panic = panics[0]
        assert panic.time == datetime.fromtimestamp(START_S + 30, UTC)
        assert panic.geofence_id is None
        assert abs(panic.details["lat"] - ORIGIN[0]) < 1e-3 and abs(panic.details["lon"] - ORIGIN[1]) < 1e-3
        assert panic.details["time"] is not None
        # A late uplink carrying a press is a press nobody has seen yet: reported, with its own t0.
        late = _deliver(pipeline, [_uplink(START_S - 60, panic=True)], first_f_cnt=10)[0]
        assert late.replayed and [r.alert.type for r in late.alerts] == ["panic"]
        assert late.alerts[0].alert.time == datetime.fromtimestamp(START_S - 60, UTC)


def test_low_battery_alerts_once_and_rearms_above_the_hysteresis(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        levels = [50, 19, 18, 22, 24, 25, 12, 11]
        _deliver(pipeline, [_uplink(START_S + 30 * i, battery=level) for i, level in enumerate(levels)])
        low = alerts(factory, "low_battery")
        assert [a.details["battery_pct"] for a in low] == [19, 12]
        assert low[0].time == datetime.fromtimestamp(START_S + 30 + 30, UTC)  # end of that uplink
        with factory() as session:
            assert session.scalars(select(Badge.low_battery_alerted).where(Badge.dev_eui == DEV)).one() is True


def test_a_network_servers_battery_report_raises_low_battery_like_the_badges_own(database_url: str) -> None:
    """ChirpStack's ``status`` event (the MAC layer's DevStatusAns) reports the battery too: the
    same rule, the same one alert per discharge, whichever source crosses first."""
    def status(level: int, at_s: int) -> NetworkEvent:
        return NetworkEvent(network="chirpstack", event="status", dev_eui=DEV, application_id="badges-app",
                            received_at=datetime.fromtimestamp(at_s, UTC), raw={"batteryLevel": float(level)},
                            battery_pct=level)

    with pipeline_for(database_url) as (pipeline, factory, _):
        _deliver(pipeline, [_uplink(START_S, battery=60)])
        assert pipeline.ingest(status(40, START_S + 100)).alerts == ()
        low = pipeline.ingest(status(15, START_S + 200))
        assert [(r.alert.type, r.alert.details) for r in low.alerts] == [
            ("low_battery", {"battery_pct": 15, "threshold_pct": 20, "source": "network"})]
        assert low.alerts[0].alert.time == datetime.fromtimestamp(START_S + 200, UTC)
        assert pipeline.ingest(status(14, START_S + 300)).alerts == ()
        _deliver(pipeline, [_uplink(START_S + 400, battery=13)], first_f_cnt=1)  # already reported
        assert len(alerts(factory, "low_battery")) == 1
        assert pipeline.ingest(status(30, START_S + 500)).alerts == ()  # charged: re-armed
        _deliver(pipeline, [_uplink(START_S + 600, battery=19)], first_f_cnt=2)
        assert [a.details.get("source") for a in alerts(factory, "low_battery")] == ["network", "badge"]
        unknown = NetworkEvent(network="chirpstack", event="status", dev_eui="ffffffffffffffff",
                               application_id="badges-app", received_at=datetime.now(UTC), raw={}, battery_pct=0)
        assert pipeline.ingest(unknown).alerts == ()  # no badge yet: recorded, nothing to alert


def test_offline_is_raised_once_when_due_and_rearmed_by_the_next_uplink(database_url: str) -> None:
    start_s = int(time.time()) - 3 * 3600
    with pipeline_for(database_url) as (pipeline, factory, _):
        _deliver(pipeline, [_uplink(start_s)])
        received = datetime.fromtimestamp(start_s + 30 + 2, UTC)
        due = received + timedelta(seconds=900)
        assert check_offline(factory, now=due - timedelta(seconds=1)) == []
        raised = check_offline(factory, now=due + timedelta(seconds=5))
        assert [(r.alert.type, r.alert.badge, r.alert.time) for r in raised] == [("offline", DEV, due)]
        # Where to look: the badge's last position, as GET /badges shows it.
        with factory() as session:
            badge = session.scalars(select(Badge).where(Badge.dev_eui == DEV)).one()
        details = raised[0].alert.details or {}
        assert details["last_uplink_at"] == received.isoformat() and badge.position_time is not None
        assert (details["time"], details["lat"], details["lon"]) == \
            (badge.position_time.isoformat(), badge.position_lat, badge.position_lon)
        assert details["accuracy_m"] == round(badge.position_accuracy_m or 0.0, 2) > 0.0
        assert check_offline(factory, now=due + timedelta(hours=5)) == []  # once per silence
        # A backlog message, already overdue on arrival, does not end the silence ...
        stale = _deliver(pipeline, [_uplink(start_s + 60)], first_f_cnt=1)[0]
        assert stale.alerts == ()
        # ... a fresh one does: back online, and re-armed from its reception.
        fresh_s = int(time.time()) - 40
        back = _deliver(pipeline, [_uplink(fresh_s)], first_f_cnt=2)[0]
        assert [r.alert.type for r in back.alerts] == ["back_online"]
        received2 = datetime.fromtimestamp(fresh_s + 30 + 2, UTC)
        again = check_offline(factory, now=received2 + timedelta(seconds=901))
        assert [r.alert.time for r in again] == [received2 + timedelta(seconds=900)]
        assert [a.type for a in alerts(factory)] == ["offline", "back_online", "offline"]


def test_offline_timeout_is_the_facilitys_and_inactive_badges_are_not_reported(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        _deliver(pipeline, [_uplink(START_S)])
        with factory() as session:
            session.execute(update(Facility).values(offline_timeout_s=60))
            session.commit()
        _deliver(pipeline, [_uplink(START_S + 30)], first_f_cnt=1)  # due = reception + 60 s from now on
        received = datetime.fromtimestamp(START_S + 60 + 2, UTC)
        assert [r.alert.time for r in check_offline(factory, now=received + timedelta(seconds=61))] == [
            received + timedelta(seconds=60)]
        _deliver(pipeline, [_uplink(START_S + 300)], first_f_cnt=2)
        with factory() as session:
            session.execute(update(Badge).values(active=False))
            session.commit()
        assert check_offline(factory, now=received + timedelta(days=1)) == []


def test_retention_deletes_alerts_older_than_the_facility_retention(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        _deliver(pipeline, [_uplink(START_S, panic=True), _uplink(START_S + 30, panic=True)])
        assert len(alerts(factory)) == 2
        with factory() as session:
            oldest = session.scalars(select(Alert).order_by(Alert.id)).first()
            assert oldest is not None
            session.execute(update(Alert).where(Alert.id == oldest.id)
                            .values(created_at=datetime.now(UTC) - timedelta(days=91)))
            session.commit()
        report = purge_expired(factory, pipeline.settings)
        assert report.alerts == 1
        assert len(alerts(factory)) == 1
        with factory() as session:
            session.execute(update(Facility).values(retention_days=1))
            session.execute(update(Alert).values(created_at=datetime.now(UTC) - timedelta(days=2)))
            session.commit()
        assert purge_expired(factory, pipeline.settings).alerts == 1
        assert alerts(factory) == []
