"""Benchmark: reading one badge's 24 h track back, and ingest cost vs history size.

Builds, on each backend (SQLite in a temp file; PostgreSQL in a temporary database created from
``TEST_DATABASE_URL`` or ``--database-url``):
- one badge's simulated 24 h walk (``fusion.simulator.fleet_scenario``), ingested uplink by uplink
  through the real ``app.pipeline.ingest.Pipeline`` (timing every ingest);
- ``--other-badges`` more badges' 24 h of chunks (copies of the first badge's rows under other
  badge ids), so the read is an index range scan in a table that also holds other data;
- the baseline in the same run: the same points in a classic one-row-per-point table
  ``bench_points(badge_id, time_s, lat, lon, heading, accuracy)`` indexed on (badge_id, time_s),
  also holding the other badges' points, read with one ordered range query into numpy.

Prints the median of ``--repeat`` reads of the whole 24 h for ``app.tracks.reads.read_track`` and for the
baseline, and the median ingest time per uplink at history 0 (the badge's first uplinks after the
1 Hz start) and at the end of the day (history ~24 h), which must not grow. ``--append`` writes the
figures to bench/RESULTS.md under "## bench/track_read.py".

    .venv/bin/python bench/track_read.py [--database-url URL] [--repeat 7] [--other-badges 4] [--append]
"""

from __future__ import annotations

import argparse
import os
import pickle
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, insert, select, text

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.db.engine import make_engine, make_session_factory  # noqa: E402
from app.db.migrate import upgrade  # noqa: E402
from app.db.models import Badge, Facility, TrackChunk  # noqa: E402
from app.pipeline.ingest import Pipeline  # noqa: E402
from app.settings import Settings  # noqa: E402
from app.tracks.reads import read_track  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import SimulatedWalk, fleet_scenario, simulate  # noqa: E402
from ingest.codec import encode_uplink  # noqa: E402
from ingest.messages import NetworkUplink  # noqa: E402
from tests.databases import fresh_postgres_database  # noqa: E402

ORIGIN = (-27.6008, -48.5194)
START_S = 1_781_000_000
DAY_S = 86400.0
DEV_EUI = "be00000000000001"
CACHE = ROOT / "bench" / "track_read_walk.tmp"  # bench/*.tmp is git-ignored
SECTION = "## bench/track_read.py"


def day_walk() -> SimulatedWalk:
    """The 24 h walk (simulating it takes ~20 s, so it is cached next to this script)."""
    key = ("v1", START_S, ORIGIN)
    if CACHE.exists():
        try:
            cached_key, walk = pickle.loads(CACHE.read_bytes())
            if cached_key == key:
                return walk  # type: ignore[no-any-return]
        except Exception:  # noqa: BLE001 - a stale or foreign cache is simply rebuilt
            pass
    walk = simulate(fleet_scenario(0, DAY_S), seed=1, start_time_s=START_S, frame=LocalFrame(*ORIGIN))
    CACHE.write_bytes(pickle.dumps((key, walk)))
    return walk


@contextmanager
def database(kind: str, admin_url: str | None) -> Iterator[str]:
    if kind == "sqlite":
        with tempfile.TemporaryDirectory() as directory:
            yield f"sqlite:///{directory}/bench.db"
        return
    assert admin_url is not None
    with fresh_postgres_database(admin_url, prefix="bt_bench") as url:
        yield url


def _message(dev_eui: str, index: int, uplink) -> NetworkUplink:  # type: ignore[no-untyped-def]
    return NetworkUplink(
        network="ttn", dev_eui=dev_eui, application_id="bench", f_cnt=index, f_port=1,
        payload=encode_uplink(uplink), received_at=datetime.fromtimestamp(uplink.end_s + 2, tz=UTC),
        raw={"bench": index},
    )


def _timed_ingest(pipeline: Pipeline, message: NetworkUplink) -> float:
    started = time.perf_counter()
    outcome = pipeline.ingest(message)
    elapsed = time.perf_counter() - started
    if outcome.status != "processed":
        raise RuntimeError(f"{message.dev_eui} f_cnt {message.f_cnt}: {outcome.status} {outcome.error}")
    return elapsed


PROBE = 200  # uplinks per ingest-cost sample
FRESH_EUI = "be0000000000fe00"


def ingest_day(url: str, walk: SimulatedWalk) -> tuple[list[float], list[float], list[float]]:
    """Ingest the day; returns (all costs, costs at history 0, costs at ~24 h history).

    The two samples are taken interleaved, uplink by uplink, at the end of the run: the badge's
    last PROBE uplinks (24 h of history stored) alternate with a fresh badge's first PROBE
    uplinks after its 1 Hz start (no history), so both see the same database size, caches and
    machine load; only the history differs.
    """
    engine = make_engine(url)
    factory = make_session_factory(engine)
    settings = Settings(DATABASE_URL=url, BADGETRACK_ORIGIN=f"{ORIGIN[0]},{ORIGIN[1]}")  # type: ignore[call-arg]
    pipeline = Pipeline(factory, settings)
    uplinks = walk.uplinks
    head = len(uplinks) - PROBE
    try:
        costs = [_timed_ingest(pipeline, _message(DEV_EUI, i, up)) for i, up in enumerate(uplinks[:head])]
        for i, up in enumerate(uplinks[:120]):  # the fresh badge's 1 Hz start, not measured
            pipeline.ingest(_message(FRESH_EUI, i, up))
        fresh: list[float] = []
        full: list[float] = []
        for k in range(PROBE):
            full.append(_timed_ingest(pipeline, _message(DEV_EUI, head + k, uplinks[head + k])))
            fresh.append(_timed_ingest(pipeline, _message(FRESH_EUI, 120 + k, uplinks[120 + k])))
        costs.extend(full)
    finally:
        engine.dispose()
    return costs, fresh, full


def add_other_badges(engine: Engine, count: int) -> None:
    """Copies of the first badge's chunks under ``count`` more badges."""
    factory = make_session_factory(engine)
    with factory() as session, session.begin():
        facility_id = session.scalars(select(Facility.id)).first()
        first = session.scalars(select(Badge.id).where(Badge.dev_eui == DEV_EUI)).one()
        rows = [dict(row._mapping)
                for row in session.execute(select(TrackChunk.__table__).where(TrackChunk.badge_id == first))]
        for n in range(count):
            badge = Badge(dev_eui=f"be1{n:013x}", facility_id=facility_id, active=True,
                          first_seen_at=datetime.now(UTC))
            session.add(badge)
            session.flush()
            session.execute(insert(TrackChunk), [{**row, "badge_id": badge.id} for row in rows])


def build_baseline(engine: Engine, other_badges: int) -> None:
    """The one-row-per-point table with the same points for every badge."""
    with engine.begin() as connection:
        connection.execute(text(
            "CREATE TABLE bench_points (badge_id INTEGER NOT NULL, time_s DOUBLE PRECISION NOT NULL, "
            "lat DOUBLE PRECISION NOT NULL, lon DOUBLE PRECISION NOT NULL, heading REAL NOT NULL, "
            "accuracy REAL NOT NULL)"))
        connection.execute(text("CREATE INDEX ix_bench_points ON bench_points (badge_id, time_s)"))
    factory = make_session_factory(engine)
    with factory() as session:
        first = session.scalars(select(Badge.id).where(Badge.dev_eui == DEV_EUI)).one()
        track = read_track(session, first, datetime.fromtimestamp(START_S - 60, tz=UTC),
                           datetime.fromtimestamp(START_S + DAY_S + 3600, tz=UTC))
        others = list(session.scalars(select(Badge.id).where(Badge.id != first)))[:other_badges]
    columns = list(zip(track.time_s.tolist(), track.lat_deg.tolist(), track.lon_deg.tolist(),
                       track.heading_deg.tolist(), track.accuracy_m.tolist()))
    statement = text("INSERT INTO bench_points VALUES (:b, :t, :la, :lo, :h, :a)")
    for badge_id in [first, *others]:
        with engine.begin() as connection:
            connection.execute(statement, [{"b": badge_id, "t": t, "la": la, "lo": lo, "h": h, "a": a}
                                           for t, la, lo, h, a in columns])
    with engine.begin() as connection:
        connection.execute(text("ANALYZE"))


def time_reads(engine: Engine, repeat: int) -> tuple[float, float, int, int]:
    factory = make_session_factory(engine)
    start = datetime.fromtimestamp(START_S, tz=UTC)
    end = datetime.fromtimestamp(START_S + DAY_S, tz=UTC)
    with factory() as session:
        badge_id = session.scalars(select(Badge.id).where(Badge.dev_eui == DEV_EUI)).one()
    ours: list[float] = []
    base: list[float] = []
    n_ours = n_base = 0
    marker = "%s" if engine.dialect.name == "postgresql" else "?"
    query = ("SELECT time_s, lat, lon, heading, accuracy FROM bench_points "
             f"WHERE badge_id = {marker} AND time_s >= {marker} AND time_s < {marker} ORDER BY time_s")
    for _ in range(repeat):
        with factory() as session:
            started = time.perf_counter()
            track = read_track(session, badge_id, start, end)
            ours.append(time.perf_counter() - started)
            n_ours = len(track)
        with engine.connect() as connection:
            # The baseline's best case: the raw DB-API cursor (no SQLAlchemy rows) into numpy.
            cursor = connection.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
            started = time.perf_counter()
            cursor.execute(query, (badge_id, START_S, START_S + DAY_S))
            array = np.array(cursor.fetchall(), dtype=np.float64)
            base.append(time.perf_counter() - started)
            cursor.close()
            n_base = int(array.shape[0])
    return statistics.median(ours), statistics.median(base), n_ours, n_base


def run(kind: str, admin_url: str | None, walk: SimulatedWalk, repeat: int, other_badges: int) -> dict[str, float]:
    with database(kind, admin_url) as url:
        upgrade(url)
        costs, fresh, full = ingest_day(url, walk)
        engine = make_engine(url)
        try:
            add_other_badges(engine, other_badges)
            build_baseline(engine, other_badges)
            with engine.connect() as connection:
                chunks = connection.execute(text("SELECT count(*) FROM track_chunks WHERE badge_id = 1")).scalar_one()
            read_s, base_s, points, base_points = time_reads(engine, repeat)
        finally:
            engine.dispose()
    early, late = fresh, full
    return {
        "points": points, "baseline_points": base_points, "chunks": chunks, "uplinks": len(costs),
        "read_ms": read_s * 1e3, "baseline_ms": base_s * 1e3,
        "ingest_early_ms": statistics.median(early) * 1e3, "ingest_late_ms": statistics.median(late) * 1e3,
        "ingest_mean_ms": statistics.fmean(costs) * 1e3,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--database-url", default=os.environ.get("TEST_DATABASE_URL"),
                        help="PostgreSQL admin URL (a temporary database is created there)")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--other-badges", type=int, default=4)
    parser.add_argument("--append", action="store_true", help="append the figures to bench/RESULTS.md")
    args = parser.parse_args()
    walk = day_walk()
    backends = ["sqlite"] + (["postgresql"] if args.database_url else [])
    lines = []
    for kind in backends:
        figures = run(kind, args.database_url, walk, args.repeat, args.other_badges)
        line = (
            f"| {kind} | {figures['points']:,} | {figures['chunks']:,} | {figures['read_ms']:.1f} ms | "
            f"{figures['baseline_ms']:.1f} ms | {figures['baseline_ms'] / figures['read_ms']:.1f}x | "
            f"{figures['ingest_early_ms']:.2f} ms | {figures['ingest_late_ms']:.2f} ms |"
        )
        print(f"{kind}: 24 h track {figures['points']:,} points in {figures['chunks']:,} chunks "
              f"({figures['uplinks']:,} uplinks): read_track median {figures['read_ms']:.1f} ms, "
              f"one-row-per-point baseline {figures['baseline_ms']:.1f} ms ({figures['baseline_points']:,} points); "
              f"ingest per uplink median {figures['ingest_early_ms']:.2f} ms at history 0, "
              f"{figures['ingest_late_ms']:.2f} ms at 24 h history (mean {figures['ingest_mean_ms']:.2f} ms)",
              flush=True)
        lines.append(line)
    if args.append:
        append_results(lines, args)
    return 0


def append_results(lines: list[str], args: argparse.Namespace) -> None:
    path = ROOT / "bench" / "RESULTS.md"
    existing = path.read_text() if path.exists() else "# Benchmark results\n"
    command = ".venv/bin/python bench/track_read.py --append" + (
        " --database-url postgresql+psycopg://postgres@127.0.0.1:5432/test" if args.database_url else "")
    body = "\n".join([
        SECTION,
        "",
        f"`{command}` (repeat {args.repeat}, {args.other_badges} other badges; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC). Read = the whole 24 h of one badge into numpy "
        "arrays (median); baseline = the same points from a one-row-per-point table (index on badge_id, "
        "time_s) in the same database; ingest = one uplink through the pipeline incl. commit (median), "
        "for a badge without history vs. the badge with 24 h of history, interleaved in the same run.",
        "",
        "| backend | points | chunks | read_track | baseline | speed-up | ingest, history 0 | ingest, 24 h history |",
        "|---|---|---|---|---|---|---|---|",
        *lines,
        "",
    ])
    if SECTION in existing:
        head, _, rest = existing.partition(SECTION)
        tail = rest.split("\n## ", 1)
        existing = head + body + ("\n## " + tail[1] if len(tail) == 2 else "")
    else:
        existing = existing.rstrip("\n") + "\n\n" + body
    path.write_text(existing)


if __name__ == "__main__":
    raise SystemExit(main())
