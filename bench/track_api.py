"""Benchmark: a 24-hour track (~170,000 points) through GET /api/v1/badges/{dev_eui}/track.

Seeds one badge with a simulated 24-hour walk through the real ingest path (simulator ->
ingest.codec -> app.pipeline.ingest.Pipeline), starts the real server in its own process
(``badgetrack serve`` on loopback, so client and server do not share a GIL), then times
the track request in each format (time to first byte and to the last byte, median of N runs),
against a baseline measured in the same run: read the same points with app.tracks.reads.read_track
and build the answer the obvious way, one dict per feature and json.dumps of the whole
FeatureCollection in memory (no HTTP at all, so the baseline is flattered).

    .venv/bin/python bench/track_api.py [--database-url URL] [--hours 24] [--runs 5]

Default database: a temporary SQLite file. For PostgreSQL pass e.g.
``--database-url postgresql+psycopg://postgres@127.0.0.1:5432/bench_track`` (created if absent
is NOT done: give an empty database; it is migrated).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
from sqlalchemy import select

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.api.app import (
    bootstrap,  # noqa: E402
    create_app,  # noqa: E402
)
from app.db.migrate import upgrade  # noqa: E402
from app.db.models import Badge  # noqa: E402
from app.settings import Settings  # noqa: E402
from app.tracks.reads import read_track  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import fleet_scenario, simulate  # noqa: E402
from ingest.codec import encode_uplink  # noqa: E402
from ingest.messages import NetworkUplink  # noqa: E402
from tests.live_server import free_port  # noqa: E402

ORIGIN = (-23.5614, -46.6559)
TOKEN = "bench-operator-token"
DEV_EUI = "beef00000000b001"


def seed(app: object, hours: float) -> tuple[datetime, datetime, int, float]:
    """Ingest a walk of ``hours`` badge hours ending about now; returns (start, end, uplinks, seconds)."""
    duration_s = hours * 3600.0
    start_s = int(time.time() - duration_s - 600)
    walk = simulate(fleet_scenario(3, duration_s), 3, start_time_s=start_s, frame=LocalFrame(*ORIGIN))
    pipeline = app.state.pipeline  # type: ignore[attr-defined]
    began = time.perf_counter()
    for f_cnt, uplink in enumerate(walk.uplinks):
        message = NetworkUplink(
            network="ttn", dev_eui=DEV_EUI, application_id="bench", f_cnt=f_cnt, f_port=1,
            payload=encode_uplink(uplink), received_at=datetime.fromtimestamp(uplink.end_s + 1.0, UTC), raw={},
        )
        outcome = pipeline.ingest(message)
        if outcome.status != "processed":
            raise RuntimeError(f"seed uplink {f_cnt}: {outcome.status} {outcome.error}")
    start = datetime.fromtimestamp(start_s - 60, UTC)
    return start, start + timedelta(hours=24), len(walk.uplinks), time.perf_counter() - began


def time_request(client: httpx.Client, url: str, params: dict[str, str]) -> tuple[float, float, int]:
    """(seconds to first body byte, seconds to last byte, bytes)."""
    began = time.perf_counter()
    first = None
    size = 0
    with client.stream("GET", url, params=params) as response:
        response.raise_for_status()
        for piece in response.iter_raw():
            if first is None:
                first = time.perf_counter() - began
            size += len(piece)
    return first or 0.0, time.perf_counter() - began, size


def baseline(app: object, start: datetime, end: datetime) -> tuple[float, float, int, int]:
    """read_track + per-point dicts + json.dumps: (read s, total s, bytes, points)."""
    with app.state.session_factory() as session:  # type: ignore[attr-defined]
        badge_id = session.scalars(select(Badge.id).where(Badge.dev_eui == DEV_EUI)).one()
        began = time.perf_counter()
        track = read_track(session, badge_id, start, end)
        read_s = time.perf_counter() - began
    features = [
        {
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
            "properties": {
                "time": datetime.fromtimestamp(float(t), UTC).isoformat().replace("+00:00", "Z"),
                "accuracy_m": round(float(acc), 2),
                "heading_deg": round(float(hdg), 2),
            },
        }
        for t, lat, lon, hdg, acc in zip(track.time_s, track.lat_deg, track.lon_deg, track.heading_deg,
                                         track.accuracy_m, strict=True)
    ]
    body = json.dumps({"type": "FeatureCollection", "features": features}).encode()
    return read_s, time.perf_counter() - began, len(body), len(track)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--database-url")
    parser.add_argument("--hours", type=float, default=24.0)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bt-bench-") as tmp:
        url = args.database_url or f"sqlite:///{Path(tmp) / 'bench.db'}"
        upgrade(url)
        settings = Settings(_env_file=None, DATABASE_URL=url, BADGETRACK_OPERATOR_TOKEN=TOKEN,  # type: ignore[call-arg]
                            BADGETRACK_ORIGIN=f"{ORIGIN[0]},{ORIGIN[1]}", BADGETRACK_RETENTION_INTERVAL_S=0,
                            BADGETRACK_LOG_LEVEL="WARNING")
        app = create_app(settings)
        bootstrap(app)  # default facility (origin) and the operator key, as the server's startup does
        start, end, uplinks, seed_s = seed(app, args.hours)
        backend = url.split(":", 1)[0]
        print(f"bench/track_api.py: backend {backend}, {args.hours:g} h walk, {uplinks} uplinks seeded "
              f"through the pipeline in {seed_s:.1f} s; {args.runs} runs each, median")
        read_s, base_s, base_bytes, points = baseline(app, start, end)
        base_runs = [baseline(app, start, end)[1] for _ in range(args.runs - 1)] + [base_s]
        app.state.engine.dispose()
        port = free_port()
        env = {**os.environ, "DATABASE_URL": url, "BADGETRACK_OPERATOR_TOKEN": TOKEN,
               "BADGETRACK_LOG_LEVEL": "WARNING", "BADGETRACK_RETENTION_INTERVAL_S": "0"}
        server = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env,
                                  cwd=Path(__file__).resolve().parents[1], stdout=subprocess.DEVNULL)
        try:
            base_url = f"http://127.0.0.1:{port}"
            deadline = time.monotonic() + 60
            while True:
                try:
                    httpx.get(f"{base_url}/openapi.json", timeout=2).raise_for_status()
                    break
                except httpx.HTTPError:
                    if time.monotonic() > deadline or server.poll() is not None:
                        raise RuntimeError("server did not start") from None
                    time.sleep(0.2)
            print(f"points in the 24 h range: {points}")
            print()
            print("| what | first byte | total | size | points/s |")
            print("|---|---|---|---|---|")
            base_med = statistics.median(base_runs)
            print(f"| baseline: read_track + dicts + json.dumps (in process, no HTTP) | — | {base_med * 1000:.0f} ms "
                  f"| {base_bytes / 1e6:.1f} MB | {points / base_med:,.0f} |")
            print(f"| read_track alone (in process) | — | {read_s * 1000:.0f} ms | — | {points / read_s:,.0f} |")
            geo = base_med
            with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=120) as client:
                path = f"/api/v1/badges/{DEV_EUI}/track"
                for fmt in ("geojson", "gpx", "csv"):
                    params = {"start": start.isoformat(), "end": end.isoformat(), "format": fmt}
                    time_request(client, path, params)  # warm-up (imports, caches)
                    runs = [time_request(client, path, params) for _ in range(args.runs)]
                    ttfb = statistics.median(r[0] for r in runs)
                    total = statistics.median(r[1] for r in runs)
                    size = runs[0][2]
                    if fmt == "geojson":
                        geo = total
                    print(f"| GET track format={fmt} (HTTP, loopback) | {ttfb * 1000:.0f} ms | {total * 1000:.0f} ms "
                          f"| {size / 1e6:.1f} MB | {points / total:,.0f} |")
            print()
            print(f"GeoJSON over HTTP vs the in-process baseline: {base_med / geo:.1f}x faster "
                  f"({geo * 1000:.0f} ms vs {base_med * 1000:.0f} ms)")
        finally:
            server.terminate()
            server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
