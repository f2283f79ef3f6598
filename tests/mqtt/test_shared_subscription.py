"""Two ``badgetrack mqtt`` processes sharing one subscription (``$share/<group>/...``) on the real
Mosquitto and PostgreSQL store the same tracks as one process: the broker splits the messages
between them, the badge row lock and the replay of late uplinks keep each badge's track as if
its uplinks had arrived in order."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from app.cli.simulate import ScheduledUplink, SimulateOptions, fleet_schedule
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.db.models import Badge
from app.tracks.reads import read_track
from ingest.chirpstack import chirpstack_up_body
from ingest.mqtt_topics import shared_subscription
from tests.databases import fresh_postgres_database, stored_uplinks
from tests.e2e.conftest import ORIGIN, CliRun, badgetrack_cli
from tests.mqtt.broker import broker_options, broker_url, forget_session, publish, unique

REPO = Path(__file__).resolve().parents[2]
BADGES = 6


_FLEET = SimulateOptions(url="http://unused", token="unused", badges=BADGES, period_s=30.0, duration_s=300.0,
                         walks=BADGES, dev_eui_prefix="70b3d5499b")


def _messages(application_id: str, schedule: list[list[ScheduledUplink]]) -> list[tuple[str, bytes]]:
    """Every badge's uplinks in arrival order (the badges' n-th uplinks, then the (n+1)-th)."""
    options = _FLEET
    rounds = min(len(uplinks) for uplinks in schedule)
    return [
        (f"application/{application_id}/device/{options.dev_eui(b)}/event/up",
         json.dumps(chirpstack_up_body(dev_eui=options.dev_eui(b), f_cnt=schedule[b][n].f_cnt,
                                       payload=schedule[b][n].payload, received_at=datetime.now(UTC),
                                       application_id=application_id)).encode())
        for n in range(rounds) for b in range(BADGES)
    ]


@contextmanager
def _mqtt_processes(
    database_url: str, application_id: str, client_ids: list[str], group: str
) -> Iterator[list[CliRun]]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_")}
    env.update(DATABASE_URL=database_url, BADGETRACK_ORIGIN=f"{ORIGIN[0]},{ORIGIN[1]}",
               BADGETRACK_MQTT_SHARE_GROUP=group, BADGETRACK_LOG_LEVEL="INFO",
               BADGETRACK_OFFLINE_CHECK_INTERVAL_S="0")
    with ExitStack() as stack:
        runs = [stack.enter_context(badgetrack_cli(
            ["mqtt", "--url", broker_url(), "--client-id", client_id,
             "--topic", f"application/{application_id}/device/+/event/+"], cwd=REPO, env=env))
            for client_id in client_ids]
        deadline = time.monotonic() + 60
        while not all("mqtt subscribed" in run.stderr for run in runs):
            assert time.monotonic() < deadline and all(r.process.poll() is None for r in runs), \
                "\n".join(r.stderr for r in runs)
            time.sleep(0.1)
        yield runs
        for run in runs:
            run.process.send_signal(signal.SIGTERM)
            run.process.wait(timeout=30)


def _tracks(url: str) -> dict[str, np.ndarray]:
    engine = make_engine(url)
    start, end = datetime(2000, 1, 1, tzinfo=UTC), datetime(2100, 1, 1, tzinfo=UTC)
    with make_session_factory(engine)() as session:
        tracks = {}
        for badge in session.scalars(select(Badge)):
            arrays = read_track(session, badge.id, start, end)
            tracks[badge.dev_eui] = np.column_stack([arrays.time_s, arrays.lat_deg, arrays.lon_deg])
    engine.dispose()
    return tracks


def _run(url: str, schedule: list[list[ScheduledUplink]], client_ids: list[str], group: str) -> list[int]:
    """Publish the fleet to ``client_ids`` sharing ``group``; the messages each process processed."""
    application_id = unique("shared")
    messages = _messages(application_id, schedule)
    with _mqtt_processes(url, application_id, client_ids, group) as runs:
        publish(broker_options(), messages)
        deadline = time.monotonic() + 120
        while stored_uplinks(url) < len(messages):
            assert time.monotonic() < deadline, f"{stored_uplinks(url)} of {len(messages)} stored"
            time.sleep(0.2)
    for client_id in client_ids:
        forget_session(broker_options(client_id=client_id))
    assert stored_uplinks(url) == len(messages)
    return [int(re.findall(r'mqtt stopped".*?processed=(\d+)', run.stderr)[-1]) for run in runs]


def test_two_processes_sharing_a_subscription_store_the_tracks_of_one(database_url: str) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("several processes ingesting at once: the PostgreSQL deployment (row locks)")
    broker_options()
    admin_url = os.environ["TEST_DATABASE_URL"]
    schedule = fleet_schedule(_FLEET, int(time.time()) - 3600)
    alone = _run(database_url, schedule, [unique("bt-share-one")], unique("one"))
    with fresh_postgres_database(admin_url, prefix="bt_test_shared") as shared_url:
        upgrade(shared_url)
        group = unique("two")
        shared = _run(shared_url, schedule, [unique("bt-share-a"), unique("bt-share-b")], group)
        tracks_alone, tracks_shared = _tracks(database_url), _tracks(shared_url)
    assert sum(alone) == sum(shared) and all(count > 0 for count in shared)  # the broker split them
    assert sorted(tracks_alone) == sorted(tracks_shared) and len(tracks_alone) == BADGES
    for dev_eui, track in tracks_alone.items():
        assert len(track) > 10
        np.testing.assert_allclose(tracks_shared[dev_eui], track, rtol=0, atol=1e-9)


def test_a_share_group_prefixes_every_filter() -> None:
    assert shared_subscription("v3/+/devices/+/#", "badgetrack") == "$share/badgetrack/v3/+/devices/+/#"
    assert shared_subscription("application/+/device/+/event/+", None) == "application/+/device/+/event/+"
    for bad in ("a/b", "a+", "#", "$x"):
        with pytest.raises(ValueError):
            shared_subscription("x/#", bad)
