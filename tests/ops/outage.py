"""A test PostgreSQL database reached through a loopback proxy that the outage tests cut (a
restart, as the clients see it) and stall (as SIGSTOP of the server would), without touching the
server itself: other tests, and other checkouts' tests, use it at the same time."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import pytest
from sqlalchemy import func, select
from sqlalchemy.engine import make_url

from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.db.models import Badge
from app.db.models import Uplink as UplinkRow
from app.settings import Settings
from tests.databases import fresh_postgres_database
from tests.mqtt.proxy import TcpProxy

# The outage tests check the production answer times: the test servers' make_settings give the
# ingest deadline's database probe 10 s (a slow CI machine is not an outage); these put it back.
PRODUCTION_PROBE = {"BADGETRACK_INGEST_PROBE_S": Settings.model_fields["ingest_probe_s"].default}


@dataclass
class ProxiedDatabase:
    url: str  # direct, for the test's own checks
    proxied_url: str  # through the proxy, for the server under test
    proxy: TcpProxy


@contextmanager
def proxied_postgres() -> Iterator[ProxiedDatabase]:
    """A fresh migrated PostgreSQL database and a proxy in front of it; whatever happens in the
    block, the proxy's connections are released and the database dropped afterwards."""
    admin_url = os.environ.get("TEST_DATABASE_URL")
    if not admin_url:
        if os.environ.get("CI"):
            pytest.fail("CI must set TEST_DATABASE_URL: the outage tests need PostgreSQL")
        pytest.skip("TEST_DATABASE_URL not set: PostgreSQL outage not tested")
    with fresh_postgres_database(admin_url, prefix="bt_outage") as url:
        upgrade(url)
        direct = make_url(url)
        proxy = TcpProxy((direct.host or "127.0.0.1", direct.port or 5432))
        proxy.start()
        proxied = direct.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
        try:
            yield ProxiedDatabase(url, proxied, proxy)
        finally:
            proxy.resume()
            proxy.cut()


def stored_frames(database_url: str) -> dict[tuple[str, int], int]:
    """How many raw uplinks each (DevEUI, frame counter) has in the archive."""
    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            rows = session.execute(
                select(Badge.dev_eui, UplinkRow.f_cnt, func.count())
                .join(Badge, Badge.id == UplinkRow.badge_id)
                .group_by(Badge.dev_eui, UplinkRow.f_cnt)
            ).all()
        return {(dev_eui, int(f_cnt or 0)): int(count) for dev_eui, f_cnt, count in rows}
    finally:
        engine.dispose()


def stored_statuses(database_url: str) -> dict[str, int]:
    """How many raw uplinks the archive holds of each status (processed, duplicate, decode_error, ...)."""
    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            rows = session.execute(select(UplinkRow.status, func.count()).group_by(UplinkRow.status)).all()
        return {str(status): int(count) for status, count in rows}
    finally:
        engine.dispose()
