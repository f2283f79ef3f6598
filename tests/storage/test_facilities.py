"""Facility resolution (mapping table, settings mapping, ingest key, default) and frame origin."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge, Facility, FacilityApplication
from app.pipeline.facilities import ensure_default_facility, facility_frame, resolve_facility
from app.pipeline.ingest import ForeignDeviceError
from tests.storage.helpers import ORIGIN, badge_row, ingest_all, make_settings, messages, pipeline_for, walk


def _badge_facility(factory: sessionmaker[Session], dev_eui: str) -> str:
    with factory() as session:
        return session.execute(
            select(Facility.name).join(Badge, Badge.facility_id == Facility.id).where(Badge.dev_eui == dev_eui)
        ).scalar_one()


def test_resolution_order(database_url: str) -> None:
    settings = make_settings(database_url, BADGETRACK_APPLICATIONS="env-app=From Env")
    engine = make_engine(database_url)
    factory = make_session_factory(engine)
    try:
        with factory() as session, session.begin():
            mapped = Facility(name="Mapped", origin_alt_m=0.0, timezone="UTC", accuracy_target_m=10.0,
                              offline_timeout_s=900, retention_days=90, created_at=datetime.now(UTC))
            keyed = Facility(name="Keyed", origin_alt_m=0.0, timezone="UTC", accuracy_target_m=10.0,
                             offline_timeout_s=900, retention_days=90, created_at=datetime.now(UTC))
            session.add_all([mapped, keyed])
            session.flush()
            # The table wins over the settings mapping for the same application id.
            session.add_all([FacilityApplication(application_id="table-app", facility_id=mapped.id),
                             FacilityApplication(application_id="env-app", facility_id=mapped.id)])
        with factory() as session, session.begin():
            assert resolve_facility(session, "table-app", settings, key_facility_id=keyed.id).name == "Mapped"
            assert resolve_facility(session, "env-app", settings).name == "Mapped"
        settings_b = make_settings(database_url, BADGETRACK_APPLICATIONS="other-app=From Env")
        with factory() as session, session.begin():
            created = resolve_facility(session, "other-app", settings_b)
            assert created.name == "From Env" and created.origin_lat is None
            assert resolve_facility(session, "other-app", settings_b).id == created.id  # not twice
            assert resolve_facility(session, "unknown-app", settings_b, key_facility_id=keyed.id).name == "Keyed"
            default = resolve_facility(session, None, settings_b)
            assert default.name == settings_b.default_facility_name
            assert (default.origin_lat, default.origin_lon) == ORIGIN
            assert facility_frame(default) is not None and facility_frame(created) is None
            assert ensure_default_facility(session, settings_b).id == default.id
    finally:
        engine.dispose()


def test_badges_get_their_facility_from_the_message(database_url: str) -> None:
    with pipeline_for(database_url, BADGETRACK_APPLICATIONS="north-app=North") as (pipeline, factory, _engine):
        pipeline.ingest(messages(walk(40, 60.0), "ee00000000000001", application_id="north-app")[0])
        pipeline.ingest(messages(walk(41, 60.0), "ee00000000000002", application_id=None)[0])
        with factory() as session:
            north = session.scalars(select(Facility).where(Facility.name == "North")).one()
        pipeline.ingest(messages(walk(42, 60.0), "ee00000000000003", application_id=None)[0],
                        key_facility_id=north.id)
        assert _badge_facility(factory, "ee00000000000001") == "North"
        assert _badge_facility(factory, "ee00000000000002") == "default"
        assert _badge_facility(factory, "ee00000000000003") == "North"


def test_origin_comes_from_the_first_fix_when_not_configured(database_url: str) -> None:
    sim = walk(43, 300.0)
    items = messages(sim, "ee00000000000004")
    first_fix = next(u.fix for u in sim.uplinks if u.fix is not None)
    assert first_fix is not None
    with pipeline_for(database_url, BADGETRACK_ORIGIN="") as (pipeline, factory, _engine):
        assert pipeline.settings.origin is None
        statuses = ingest_all(pipeline, items)
        assert set(statuses) == {"processed"}
        with factory() as session:
            facility = session.scalars(select(Facility)).one()
            assert (facility.origin_lat, facility.origin_lon) == (first_fix.lat, first_fix.lon)
            assert facility.origin_alt_m == pytest.approx(first_fix.alt_m)
        badge = badge_row(factory, "ee00000000000004")
        assert badge.position_lat is not None
        assert abs(badge.position_lat - first_fix.lat) < 0.01


def test_an_ingest_key_of_one_facility_cannot_write_another_facilitys_badges(database_url: str) -> None:
    """Tenant isolation on the write side: only the deployment (no key facility) routes by mapping;
    a facility's key, the default facility's included, feeds that facility only."""
    with pipeline_for(database_url, BADGETRACK_APPLICATIONS="north-app=North,south-app=South") as (
        pipeline, factory, _engine
    ):
        north_first = messages(walk(44, 120.0), "ee00000000000011", application_id="north-app")
        assert pipeline.ingest(north_first[0]).status == "processed"  # no key: deployment integration
        with factory() as session, session.begin():
            settings = pipeline.settings
            north_id, south_id = (resolve_facility(session, app, settings).id for app in ("north-app", "south-app"))
            default_id = ensure_default_facility(session, settings).id
        # South's key presents North's existing badge, and a new device of an application mapped to North.
        with pytest.raises(ForeignDeviceError):
            pipeline.ingest(north_first[1], key_facility_id=south_id)
        stranger = messages(walk(45, 60.0), "ee00000000000012", application_id="north-app")[0]
        with pytest.raises(ForeignDeviceError):
            pipeline.ingest(stranger, key_facility_id=south_id)
        with factory() as session:
            assert session.scalars(select(Badge).where(Badge.dev_eui == "ee00000000000012")).one_or_none() is None
            assert badge_row(factory, "ee00000000000011").last_uplink_at == north_first[0].received_at
        with pytest.raises(ForeignDeviceError):
            pipeline.ingest(stranger, key_facility_id=default_id)
        # The deployment routes by mapping; South's key feeds its own badges.
        assert pipeline.ingest(stranger).status == "processed"
        assert _badge_facility(factory, "ee00000000000012") == "North"
        own = messages(walk(46, 60.0), "ee00000000000013", application_id="south-app")[0]
        assert pipeline.ingest(own, key_facility_id=south_id).status == "processed"
        assert pipeline.ingest(north_first[1], key_facility_id=north_id).status == "processed"
