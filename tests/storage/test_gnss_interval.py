"""GNSS on demand by interval (``BADGETRACK_GNSS_POLICY=interval``) through the real pipeline on
both databases: the badge's GNSS interval is set with command 0x01 as the policy decides, within
the facility's daily downlink budget, with the policy's state kept with the badge between
uplinks; never a 0x02 then, never for an inactive badge."""

from __future__ import annotations

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import Badge, Facility
from fusion.downlink_budget import BudgetSettings
from fusion.ekf import BadgeFilter
from fusion.gnss_policy import IntervalPolicy, PolicySettings
from fusion.simulator import shift_scenario, simulate
from tests.storage.helpers import FRAME, START_S, messages, pipeline_for

DEV = "00aa00aa00aa0e01"


def _facility(factory: sessionmaker[Session], **values: object) -> None:
    with factory() as session, session.begin():
        session.execute(update(Facility).values(**values))


def test_interval_commands_follow_the_policy_within_the_daily_budget(database_url: str) -> None:
    sim = simulate(shift_scenario(), 3, start_time_s=START_S, frame=FRAME)
    items = messages(sim, DEV)
    with pipeline_for(database_url, BADGETRACK_GNSS_POLICY="interval") as (pipeline, factory, _):
        outcomes = [pipeline.ingest(items[0])]
        _facility(factory, accuracy_target_m=6.0, daily_downlink_budget=2)
        outcomes += [pipeline.ingest(message) for message in items[1:]]
        assert all(o.status == "processed" and not o.fix_requested for o in outcomes)
        sent = [o.gnss_interval_s for o in outcomes if o.gnss_interval_s is not None]
        # The same policy run beside the pipeline on the same uplinks decides the same.
        policy = IntervalPolicy(PolicySettings(target_m=6.0, budget=BudgetSettings(per_day=2)), 240.0,
                                items[0].received_at.timestamp())
        badge_filter, expected = BadgeFilter(), []
        for index, (uplink, message) in enumerate(zip(sim.uplinks, items)):
            badge_filter.process(uplink, FRAME)
            if index == 0:  # the pipeline's policy started with the default target and budget
                continue
            command = policy.after_uplink(segments=uplink.segments, end_s=uplink.end_s, fix_time_s=uplink.fix_time_s,
                                          filter_state=badge_filter, received_s=message.received_at.timestamp())
            if command is not None:
                expected.append(command)
        assert 1 <= len(sent) <= 2 and sent == expected[:len(sent)], (sent, expected)
        assert all(60 <= s <= 1800 for s in sent)
        with factory() as session:
            state = session.scalars(select(Badge.gnss_policy_state).where(Badge.dev_eui == DEV)).one()
        assert state is not None and len(state["budget"]["sent_s"]) == len(sent)


def test_no_interval_for_an_inactive_badge_nor_with_gnss_on_demand_off(database_url: str) -> None:
    sim = simulate(shift_scenario(), 4, start_time_s=START_S, frame=FRAME)
    items = messages(sim, DEV)
    with pipeline_for(database_url, BADGETRACK_GNSS_POLICY="interval", BADGETRACK_FIX_ON_DEMAND=False) as (
            pipeline, _, _):
        assert not any(pipeline.ingest(m).gnss_interval_s for m in items[:60])
    with pipeline_for(database_url, BADGETRACK_GNSS_POLICY="interval") as (pipeline, factory, _):
        with factory() as session, session.begin():
            session.execute(update(Badge).where(Badge.dev_eui == DEV).values(active=False, gnss_policy_state=None))
        assert not any(pipeline.ingest(m).gnss_interval_s for m in items[60:])
        with factory() as session:
            assert session.scalars(select(Badge.gnss_policy_state).where(Badge.dev_eui == DEV)).one() is None
