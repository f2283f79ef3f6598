"""GNSS on demand through the real pipeline on both databases: a badge whose 95 % radius grows
past its facility's ``accuracy_target_m`` is asked for a fix (protocol command 0x02), at most once
per ``BADGETRACK_FIX_REQUEST_INTERVAL_S``; never an inactive badge, a badge within the target,
or with the feature off; never on a late (replayed) uplink."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import Badge, Facility
from fusion.simulator import Phase, Scenario, Walk, simulate
from fusion.uplink import Fix, Segment, Uplink
from ingest.codec import encode_uplink
from tests.storage.helpers import FRAME, START_S, later, messages, pipeline_for, uplink_message

DEV = "00aa00aa00aa0f1c"
INTERVAL_S = 120.0


def dead_reckoning_walk(seed: int = 7) -> Any:
    """Ten minutes of walking a square, 1 Hz fixes for the first minute only, 30-s uplinks: the
    accuracy radius grows without bound after the first minute."""
    scenario = Scenario(
        name="open-loop", duration_s=600.0, start_north_m=0.0, start_east_m=0.0,
        legs=(Walk(80.0, 0.0), Walk(80.0, 80.0), Walk(0.0, 80.0), Walk(0.0, 0.0)), repeat_legs=True,
        fix_schedule=(Phase(60.0, 1.0), Phase(math.inf, 1e6)), uplink_schedule=(Phase(math.inf, 30.0),),
        style="medium",
    )
    return simulate(scenario, seed, start_time_s=START_S, frame=FRAME)


def newest_accuracy_m(outcome: Any) -> float:
    return float(outcome.points.accuracy_m[-1]) if len(outcome.points) else math.inf


def set_target(factory: sessionmaker[Session], target_m: float) -> None:
    with factory() as session, session.begin():
        session.execute(update(Facility).values(accuracy_target_m=target_m))


def test_a_badge_beyond_its_accuracy_target_is_asked_for_a_fix_at_most_once_per_interval(database_url: str) -> None:
    with pipeline_for(database_url, BADGETRACK_FIX_REQUEST_INTERVAL_S=INTERVAL_S) as (pipeline, factory, _):
        items = messages(dead_reckoning_walk(), DEV)
        outcomes = [pipeline.ingest(items[0])]
        set_target(factory, 10.0)
        outcomes += [pipeline.ingest(message) for message in items[1:]]
        accuracy = np.array([newest_accuracy_m(o) for o in outcomes])
        assert accuracy.min() < 10.0 < accuracy.max(), accuracy  # the walk does cross the target
        # The rule, replayed from the outcomes: beyond the target and the interval since the last ask.
        expected, last_s = [], -math.inf
        for message, radius in zip(items, accuracy):
            received_s = message.received_at.timestamp()
            wanted = radius > 10.0 and received_s - last_s >= INTERVAL_S
            expected.append(wanted)
            last_s = received_s if wanted else last_s
        asked = [o.fix_requested for o in outcomes]
        assert asked == expected and 2 <= sum(asked) < len(asked) // 2, (asked, accuracy)
        with factory() as session:
            stored = session.scalars(select(Badge.fix_requested_at).where(Badge.dev_eui == DEV)).one()
        last_asked = max(m.received_at for m, a in zip(items, asked) if a)
        assert stored is not None and abs((stored.replace(tzinfo=None) - last_asked.replace(tzinfo=None))
                                          .total_seconds()) < 1e-3


def test_no_fix_is_asked_within_the_target_of_an_inactive_badge_or_with_the_feature_off(database_url: str) -> None:
    items = messages(dead_reckoning_walk(), DEV)
    with pipeline_for(database_url, BADGETRACK_FIX_REQUEST_INTERVAL_S=0.0) as (pipeline, factory, _):
        pipeline.ingest(items[0])  # creates the facility
        set_target(factory, 10_000.0)  # a facility content with coarse positions
        assert not any(pipeline.ingest(message).fix_requested for message in items[1:8])
        set_target(factory, 1.0)
        with factory() as session, session.begin():
            session.execute(update(Badge).where(Badge.dev_eui == DEV).values(active=False))  # not worn
        assert not any(pipeline.ingest(message).fix_requested for message in items[8:])
    other = messages(dead_reckoning_walk(), "00aa00aa00aa0f1d")  # same database, another badge
    with pipeline_for(database_url, BADGETRACK_FIX_ON_DEMAND=False, BADGETRACK_FIX_REQUEST_INTERVAL_S=0.0) as (
            pipeline, factory, _):
        assert not any(pipeline.ingest(message).fix_requested for message in other)


def test_a_late_uplink_asks_nothing(database_url: str) -> None:
    """Only the badge's newest uplink says where it is now; a replay of the past does not ask."""
    with pipeline_for(database_url, BADGETRACK_FIX_REQUEST_INTERVAL_S=0.0) as (pipeline, factory, _):
        items = messages(dead_reckoning_walk(), DEV)
        held = items[-4]
        pipeline.ingest(items[0])
        set_target(factory, 1.0)
        for message in items[1:]:
            if message is not held:
                assert pipeline.ingest(message).fix_requested  # every one: interval 0, target 1 m
        late = pipeline.ingest(later(held, 200.0))
        assert late.replayed and not late.fix_requested
        assert held.received_at + timedelta(seconds=200) > items[-1].received_at  # received last, too


def test_a_still_wearer_is_asked_until_a_fix_comes_then_not_until_walking(database_url: str) -> None:
    """Standing, one fix is all the position can get (a 4 m hacc alone is a ~10 m circle): after
    the answer no more requests while still, however large the circle; walking resumes them."""
    fix = Fix(offset_s=5.0, lat=-27.6008, lon=-48.5194, alt_m=10, hacc_m=4.0, course_deg=None, cacc_deg=None)
    standing = Segment(0, 30.0, 0.0, 0.0)
    walking = Segment(50, 30.0, 6.0, 0.5)

    def uplink(k: int, segment: Segment, with_fix: bool = False) -> Uplink:
        return Uplink(t0=START_S + 30 * k, segments=(segment,), fix=fix if with_fix else None)

    uplinks = [uplink(0, standing, True), uplink(1, standing), uplink(2, standing, True)]
    uplinks += [uplink(k, standing) for k in range(3, 8)] + [uplink(8, walking), uplink(9, walking)]
    with pipeline_for(database_url, BADGETRACK_FIX_REQUEST_INTERVAL_S=0.0) as (pipeline, factory, _):
        outcomes = []
        for k, item in enumerate(uplinks):
            message = uplink_message(DEV, encode_uplink(item), f_cnt=k,
                                     received_at=datetime.fromtimestamp(item.end_s + 2, UTC))
            outcomes.append(pipeline.ingest(message))
            if k == 0:
                set_target(factory, 1.0)  # every circle is larger
        asked = [o.fix_requested for o in outcomes]
        # 1: still, never asked: asked. 2 carries a fix taken after that request (the answer):
        # from then on, still, not asked (interval 0 and a 1 m target notwithstanding); 8-9 walk.
        assert asked[1:] == [True, False, False, False, False, False, False, True, True], asked
