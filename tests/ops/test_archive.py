"""``badgetrack archive export`` / ``import`` as the backup: SQLite -> PostgreSQL -> SQLite, and
``badgetrack reprocess`` on each copy rebuilds tracks identical to the ones live ingestion made."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

from sqlalchemy import select

from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.db.models import Badge, TrackChunk
from app.pipeline.ingest import Pipeline
from tests.api.conftest import simulated_messages
from tests.conftest import backend_database
from tests.e2e.conftest import make_settings
from tests.ops.cli import REPO, cli_env

ORIGIN = (-27.6008, -48.5187)  # tests.e2e.conftest.ORIGIN, the facility's BADGETRACK_ORIGIN
BADGES = ("70b3d57ed000a001", "70b3d57ed000a002")


def _badgetrack(database_url: str, *args: str) -> subprocess.CompletedProcess[str]:
    result = subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, env=cli_env(DATABASE_URL=database_url),
                            capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return result


def _tracks(database_url: str) -> dict[str, tuple[bytes, ...]]:
    """Every badge's track (chunk arrays in time order), as stored bytes."""
    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            rows = session.execute(
                select(Badge.dev_eui, TrackChunk).join(Badge, Badge.id == TrackChunk.badge_id)
                .order_by(Badge.dev_eui, TrackChunk.t_start)
            ).all()
    finally:
        engine.dispose()
    tracks: dict[str, list[bytes]] = {}
    for dev_eui, chunk in rows:
        tracks.setdefault(dev_eui, []).extend(
            [chunk.time_s, chunk.lat_deg, chunk.lon_deg, chunk.heading_deg, chunk.accuracy_m])
    return {dev_eui: tuple(parts) for dev_eui, parts in tracks.items()}


def test_export_import_reprocess_round_trip_reproduces_the_tracks(tmp_path: Path) -> None:
    source = f"sqlite:///{tmp_path / 'source.db'}"
    upgrade(source)
    engine = make_engine(source)
    pipeline = Pipeline(make_session_factory(engine), make_settings(source))
    start = int(time.time()) - 4 * 3600
    ingested = 0
    for seed, dev_eui in enumerate(BADGES):
        for message in simulated_messages(dev_eui, "site", ORIGIN, seed=seed, start_time_s=start):
            assert pipeline.ingest(message).status == "processed"
            ingested += 1
    engine.dispose()
    live = _tracks(source)
    assert set(live) == set(BADGES) and all(live.values())

    export = tmp_path / "archive.ndjson"
    result = _badgetrack(source, "archive", "export", "--output", str(export))
    assert "archive export" in result.stderr  # the progress display
    records = [json.loads(line) for line in export.read_text().splitlines()]
    uplinks = [record for record in records if record["kind"] == "uplink"]
    assert {record["kind"] for record in records} == {"facility", "badge", "uplink"}
    assert len(uplinks) == ingested

    with backend_database("postgresql", tmp_path) as postgres:
        _badgetrack(postgres, "archive", "import", str(export))
        _badgetrack(postgres, "archive", "import", str(export))  # again: nothing twice
        _badgetrack(postgres, "reprocess")
        assert _tracks(postgres) == live
        back = tmp_path / "back.ndjson"
        _badgetrack(postgres, "archive", "export", "-o", str(back))
    copy = f"sqlite:///{tmp_path / 'copy.db'}"
    _badgetrack(copy, "archive", "import", str(back))
    _badgetrack(copy, "reprocess")
    assert _tracks(copy) == live
    assert len([line for line in back.read_text().splitlines() if '"kind":"uplink"' in line]) == len(uplinks)


def test_export_by_time_range_and_facility(tmp_path: Path) -> None:
    database = f"sqlite:///{tmp_path / 'range.db'}"
    upgrade(database)
    engine = make_engine(database)
    pipeline = Pipeline(make_session_factory(engine), make_settings(database))
    messages = simulated_messages(BADGES[0], "site", ORIGIN, seed=3, start_time_s=int(time.time()) - 4 * 3600)
    for message in messages:
        pipeline.ingest(message)
    engine.dispose()
    middle = messages[len(messages) // 2].received_at
    since, until = middle - timedelta(minutes=3), middle + timedelta(minutes=3)
    expected = sum(since <= message.received_at < until for message in messages)
    out = _badgetrack(database, "archive", "export", "--since", since.isoformat(), "--until", until.isoformat()).stdout
    received = [datetime.fromisoformat(json.loads(line)["received_at"]) for line in out.splitlines()
                if '"kind":"uplink"' in line]
    assert len(received) == expected > 0
    assert all(since <= moment.astimezone(UTC) < until for moment in received)
    other = _badgetrack(database, "archive", "export", "--facility", "no-such-facility").stdout
    assert other == ""
