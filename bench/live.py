"""Live stream benchmark: what streaming costs an ingest, and how fast positions reach clients.

Three measurements, each against its baseline in the same run:

1. ``publish_outcome`` on the ingest path (the only thing ingestion pays for the stream), per
   call, for an outcome of 60 new points: hub in-process with 0 and with N subscribers, and hub
   with Redis (hand-off to the publisher thread). Baseline: ``Pipeline.ingest`` of one uplink.
2. Webhook ingest throughput (TTS route, real uvicorn on loopback, SQLite) with no client
   connected vs N WebSocket clients receiving every position.
3. Latency from posting an uplink to its position arriving at a client, against the webhook's
   own round trip (the 200); in-process vs through Redis (127.0.0.1:6379; skipped if down).

Run: ``.venv/bin/python bench/live.py [--clients 50] [--uplinks 200]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import multiprocessing
import sys
import tempfile
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.api.app import create_app  # noqa: E402
from app.db.migrate import upgrade  # noqa: E402
from app.notify.live import LiveFilter, LiveHub  # noqa: E402
from app.settings import Settings  # noqa: E402
from app.tracks.chunks import TrackArrays  # noqa: E402
from fusion.uplink import Fix, Segment, Uplink  # noqa: E402
from ingest.codec import encode_uplink  # noqa: E402
from ingest.ttn import ttn_uplink_body  # noqa: E402
from tests.live_server import live_server  # noqa: E402

ORIGIN = (-23.5614, -46.6559)
INGEST = "bench-ingest-token"
ADMIN = "bench-admin-token"
REDIS_URL = "redis://127.0.0.1:6379/0"


def _settings(database_url: str, **extra: Any) -> Settings:
    return Settings(_env_file=None, DATABASE_URL=database_url, BADGETRACK_INGEST_TOKEN=INGEST,  # type: ignore[call-arg]
                    BADGETRACK_ADMIN_TOKEN=ADMIN, BADGETRACK_ORIGIN=f"{ORIGIN[0]},{ORIGIN[1]}",
                    BADGETRACK_RETENTION_INTERVAL_S=0, **extra)


def _walk(count: int) -> list[Uplink]:
    start_s = int(time.time()) - 30 * count - 120
    uplinks = []
    for index in range(count):
        fix = None
        if index % 8 == 0:
            fix = Fix(offset_s=1.0, lat=round(ORIGIN[0] + index * 1e-5, 7), lon=ORIGIN[1], alt_m=5, hacc_m=3.0,
                      course_deg=0.0, cacc_deg=10)
        uplinks.append(Uplink(t0=start_s + 30 * index,
                              segments=(Segment(40, 25.0, 6.0, 1.0), Segment(0, 5.0, 0.0, 0.0)), fix=fix))
    return uplinks


def _bodies(dev_eui: str, uplinks: list[Uplink]) -> list[dict[str, Any]]:
    return [ttn_uplink_body(dev_eui=dev_eui, f_cnt=i, payload=encode_uplink(u),
                            received_at=datetime.fromtimestamp(u.end_s + 1.5, UTC), application_id="bench")
            for i, u in enumerate(uplinks)]


def _outcome(points: int = 60) -> Any:
    n = points
    arrays = TrackArrays(np.linspace(1.7e9, 1.7e9 + 30, n), np.full(n, ORIGIN[0]), np.full(n, ORIGIN[1]),
                         np.full(n, 90.0, np.float32), np.full(n, 4.0, np.float32))
    return SimpleNamespace(status="processed", dev_eui="a" * 16, facility_id=1, replayed=False, points=arrays)


def _per_call_us(function: Any, calls: int) -> float:
    started = time.perf_counter()
    for _ in range(calls):
        function()
    return (time.perf_counter() - started) / calls * 1e6


async def _publish_costs(clients: int, redis_ok: bool) -> dict[str, float]:
    outcome = _outcome()
    costs = {}
    logging.getLogger("app.notify.live").setLevel(logging.ERROR)  # the lagging-subscriber warnings are expected here
    hub = LiveHub()
    hub.start(asyncio.get_running_loop())
    costs["in-process, 0 subscribers"] = _per_call_us(lambda: hub.publish_outcome(outcome), 20_000)
    for _ in range(clients):
        hub.subscribe(LiveFilter(facility_id=1), max_queued=10)
    costs[f"in-process, {clients} subscribers (publisher side)"] = _per_call_us(
        lambda: hub.publish_outcome(outcome), 20_000
    )
    started = time.perf_counter()
    await asyncio.sleep(0)  # run the scheduled deliveries
    while hub.stats()["delivered"] < 20_000 * clients:
        await asyncio.sleep(0.001)
    costs[f"in-process, {clients} subscribers (loop side, per message)"] = (
        (time.perf_counter() - started) / 20_000 * 1e6
    )
    hub.stop()
    if redis_ok:
        hub = LiveHub(REDIS_URL, channel=f"bench:{uuid.uuid4().hex}")
        hub.start()
        costs["redis hand-off"] = _per_call_us(lambda: hub.publish_outcome(outcome), 20_000)
        hub.stop()
    return costs


def _pipeline_ingest_us(database_url: str, uplinks: int) -> float:
    from app.db.engine import make_engine, make_session_factory
    from app.pipeline.ingest import Pipeline
    from ingest.messages import NetworkUplink

    engine = make_engine(database_url)
    pipeline = Pipeline(make_session_factory(engine), _settings(database_url))
    walk = _walk(uplinks)
    messages = [NetworkUplink(network="ttn", dev_eui="b" * 16, application_id="bench", f_cnt=i, f_port=1,
                              payload=encode_uplink(u), received_at=datetime.fromtimestamp(u.end_s + 1.5, UTC), raw={})
                for i, u in enumerate(walk)]
    started = time.perf_counter()
    for message in messages:
        pipeline.ingest(message)
    elapsed = time.perf_counter() - started
    engine.dispose()
    return elapsed / uplinks * 1e6


def _clients_process(url: str, clients: int, dev_eui: str, expected: int, conn: Any) -> None:
    """Child process: ``clients`` WebSocket receivers (off the server's GIL); reports receipt times."""

    async def run() -> tuple[list[int], list[float]]:
        connections = [await websockets.connect(url, additional_headers={"Authorization": f"Bearer {ADMIN}"})
                       for _ in range(clients)]
        received = [0] * clients
        first_client_at: list[float] = []

        async def drain(index: int, connection: Any) -> None:
            async for text in connection:
                if json.loads(text).get("badge") == dev_eui:
                    received[index] += 1
                    if index == 0:
                        first_client_at.append(time.time())
                    if received[index] >= expected:
                        return

        conn.send("ready")
        try:
            await asyncio.wait_for(asyncio.gather(*(drain(i, c) for i, c in enumerate(connections))), 60)
        except TimeoutError:
            pass
        for connection in connections:
            await connection.close()
        return received, first_client_at

    conn.send(asyncio.run(run()))


async def _post_all(base_url: str, bodies: list[dict[str, Any]]) -> tuple[float, list[float], list[float]]:
    sent_at: list[float] = []
    round_trips: list[float] = []
    async with httpx.AsyncClient(base_url=base_url, headers={"Authorization": f"Bearer {INGEST}"}) as client:
        started = time.perf_counter()
        for body in bodies:
            sent_at.append(time.time())
            response = await client.post("/api/v1/ingest/ttn", json=body)
            round_trips.append(time.time() - sent_at[-1])
            assert response.status_code == 200, response.text
        elapsed = time.perf_counter() - started
    return len(bodies) / elapsed, sent_at, round_trips


def _ingest_run(base_url: str, clients: int, uplinks: int) -> tuple[float, list[float], list[float]]:
    """Uplinks/s through the webhook with ``clients`` receivers in another process; post -> client
    0's receipt, and post -> 200."""
    dev_eui = uuid.uuid4().hex[:16]
    bodies = _bodies(dev_eui, _walk(uplinks))
    if clients == 0:
        rate, _, round_trips = asyncio.run(_post_all(base_url, bodies))
        return rate, [], round_trips
    context = multiprocessing.get_context("spawn")
    parent, child = context.Pipe()
    url = base_url.replace("http://", "ws://") + "/api/v1/live"
    process = context.Process(target=_clients_process, args=(url, clients, dev_eui, uplinks, child))
    process.start()
    assert parent.recv() == "ready"
    rate, sent_at, round_trips = asyncio.run(_post_all(base_url, bodies))
    received, receipts = parent.recv()
    process.join(10)
    print(f"    clients received {min(received)}..{max(received)} positions of {uplinks} uplinks")
    latencies = [at - sent for at, sent in zip(receipts, sent_at, strict=False)]
    return rate, latencies, round_trips


def _ms(values: list[float]) -> str:
    if not values:
        return "n/a"
    quantiles = np.percentile(np.array(values) * 1e3, [50, 95])
    return f"p50 {quantiles[0]:.2f} ms, p95 {quantiles[1]:.2f} ms (n={len(values)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--uplinks", type=int, default=200)
    args = parser.parse_args()
    import redis

    try:
        redis_ok = bool(redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1).ping())
    except redis.RedisError:
        redis_ok = False

    with tempfile.TemporaryDirectory(prefix="bt-bench-live-") as tmp:
        database_url = f"sqlite:///{Path(tmp) / 'live.db'}"
        upgrade(database_url)
        print(f"bench/live.py: {args.clients} clients, {args.uplinks} uplinks per run, SQLite, loopback")
        print("\n1. publish_outcome per call (60 new points), vs Pipeline.ingest of one uplink")
        print(f"    baseline Pipeline.ingest: {_pipeline_ingest_us(database_url, args.uplinks):.0f} us/uplink")
        for name, value in asyncio.run(_publish_costs(args.clients, redis_ok)).items():
            print(f"    {name}: {value:.2f} us")
        logging.getLogger("app.notify.live").setLevel(logging.WARNING)

        print("\n2./3. webhook ingest with and without live clients")
        app = create_app(_settings(database_url))
        with live_server(app) as base_url:
            baseline, _, _ = _ingest_run(base_url, 0, args.uplinks)
            loaded, latencies, round_trips = _ingest_run(base_url, args.clients, args.uplinks)
            print(f"    in-process: {baseline:.0f} uplinks/s with 0 clients, {loaded:.0f} uplinks/s with "
                  f"{args.clients} clients ({(loaded / baseline - 1) * 100:+.0f} %)")
            print(f"    in-process: post -> position at a client {_ms(latencies)}; post -> 200 {_ms(round_trips)}")
        if redis_ok:
            app = create_app(_settings(database_url, BADGETRACK_REDIS_URL=REDIS_URL,
                                       BADGETRACK_REDIS_CHANNEL=f"bench:{uuid.uuid4().hex}"))
            with live_server(app) as base_url:
                app.state.live.wait_listening(5)
                loaded, latencies, round_trips = _ingest_run(base_url, args.clients, args.uplinks)
                print(f"    through Redis: {loaded:.0f} uplinks/s with {args.clients} clients; "
                      f"post -> position at a client {_ms(latencies)}; post -> 200 {_ms(round_trips)}")
        else:
            print("    Redis at 127.0.0.1:6379 down: Redis figures skipped")


if __name__ == "__main__":
    main()
