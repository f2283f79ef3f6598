"""The no-motion ("man down") alert through the real pipeline on both databases: a wearer who
has walked and then takes no step for the facility's ``no_motion_alert_s`` is reported once,
with the position; walking re-arms it; off (0) by default, never for an inactive badge, never
from a late uplink."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import Badge, Facility
from fusion.uplink import Fix, Segment, Uplink
from ingest.codec import encode_uplink
from tests.storage.helpers import ORIGIN, START_S, later, pipeline_for, uplink_message
from tests.storage.test_alerts import alerts

DEV = "00aa00aa00aa0b0d"
STILL = Segment(0, 30.0, 0.0, 0.3)  # standing: no step (the trunk sways a little)
WALK = Segment(40, 30.0, 6.0, 1.0)
FIX = Fix(offset_s=10.0, lat=ORIGIN[0], lon=ORIGIN[1], alt_m=10, hacc_m=3.0, course_deg=None, cacc_deg=None)


def _messages(pattern: str, first_f_cnt: int = 0, start_s: int = START_S) -> list[Any]:
    """One 30-s uplink per character: ``w`` walking, ``s`` still (the first carries a fix)."""
    out = []
    for k, kind in enumerate(pattern):
        uplink = Uplink(t0=start_s + 30 * k, segments=(WALK if kind == "w" else STILL,), fix=FIX if k == 0 else None)
        out.append(uplink_message(DEV, encode_uplink(uplink), f_cnt=first_f_cnt + k,
                                  received_at=datetime.fromtimestamp(uplink.end_s + 2, UTC)))
    return out


def _set(factory: sessionmaker[Session], **values: Any) -> None:
    with factory() as session, session.begin():
        session.execute(update(Facility).values(**values))


def test_a_wearer_still_for_the_facility_limit_is_reported_once_and_walking_rearms(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        items = _messages("ww" + "s" * 12 + "w" + "s" * 12)
        pipeline.ingest(items[0])
        _set(factory, no_motion_alert_s=300)
        raised = [alert for message in items[1:] for alert in pipeline.ingest(message).alerts]
        assert [r.alert.type for r in raised] == ["no_motion", "no_motion"], [r.alert.type for r in raised]
        first, second = (r.alert for r in raised)
        last_step_s = START_S + 60  # end of the second (walking) uplink
        assert first.time == datetime.fromtimestamp(last_step_s + 300, UTC)
        assert first.details["still_s"] == 300 and first.details["last_step_at"] == \
            datetime.fromtimestamp(last_step_s, UTC).isoformat()
        assert first.details["lat"] is not None and first.details["accuracy_m"] is not None
        assert second.time == datetime.fromtimestamp(START_S + 15 * 30 + 300, UTC)  # after the walk at 14
        stored = alerts(factory, "no_motion")
        assert [a.id for a in stored] == [r.alert.id for r in raised]


def test_no_motion_is_off_by_default_and_never_for_an_inactive_badge_or_a_late_uplink(database_url: str) -> None:
    with pipeline_for(database_url) as (pipeline, factory, _):
        items = _messages("ww" + "s" * 14)
        assert not any(pipeline.ingest(m).alerts for m in items[:8])  # the default: 0 = off
        _set(factory, no_motion_alert_s=60)
        with factory() as session, session.begin():
            session.execute(update(Badge).where(Badge.dev_eui == DEV).values(active=False))
        assert not any(pipeline.ingest(m).alerts for m in items[8:12])
        with factory() as session, session.begin():
            session.execute(update(Badge).where(Badge.dev_eui == DEV).values(active=True))
        held = items[12]
        for message in items[13:]:
            pipeline.ingest(message)
        assert len(alerts(factory, "no_motion")) == 1  # still since the walk: reported once
        late = pipeline.ingest(later(held, 120.0))
        assert late.replayed and late.alerts == ()
        assert held.received_at + timedelta(seconds=120) > items[-1].received_at
