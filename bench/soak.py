"""Soak: a fleet through ``badgetrack simulate`` for minutes, checked against issue 11's goals.

Goal (issue 11): "a 10-minute soak of 10,000 badges at 30 s through ``badgetrack simulate``:
nothing lost, the live stream keeps up (p99 webhook-to-WebSocket < 100 ms), server memory with
10,000 live badges < 150 MB above an idle server's."

What it runs, as production does (docker-compose.yml): ``badgetrack serve --workers N`` on a fresh
PostgreSQL database with the live stream through Redis (a channel of its own), and against it:

- ``badgetrack simulate`` in a subprocess (the load: ``--badges`` at ``--period-s`` for
  ``--duration-s``), its JSON summary read at the end;
- in this process, one WebSocket client of ``/api/v1/live`` (operator key) receiving every
  position of the fleet, and ``--probes`` probe badges of its own posting one uplink each per
  ``--probe-period-s`` through the same webhook: the time from the start of a probe's POST to
  the arrival of its position on the socket is the webhook-to-WebSocket latency (the probes'
  requests queue with the fleet's, their messages share the socket with the fleet's);
- the server's memory: RSS summed over the serve process and its workers, once idle (started,
  no badge yet: "cold"; and after the probes' first uplinks warmed every worker: "warm"), then
  every few seconds under load. The goal is read against the warm idle figure: what a server
  that has loaded its code (the filter's compiled kernels, the database pools of every worker)
  holds before it knows any badge; the cold figure is printed beside it.

Afterwards the database is counted (every acknowledged uplink stored, once) and a PASS/FAIL table
printed. Usage::

    .venv/bin/python bench/soak.py --database-url postgresql+psycopg://postgres@127.0.0.1:5432/test \\
        [--badges 10000] [--period-s 30] [--duration-s 600] [--workers 2] [--redis-url redis://127.0.0.1:6379/0]

``--redis-url none`` runs without Redis (then ``--workers 1``: the stream of one worker only).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import secrets
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

LATENCY_GOAL_MS = 100.0
MEMORY_GOAL_MB = 150.0


def rss_mb(root_pid: int) -> float:
    """Resident memory of ``root_pid`` and all its descendants (``/proc``), MiB."""
    from bench.ingest_ceiling import _processes, process_tree

    total_kb = 0
    for pid in process_tree(root_pid, _processes()):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total_kb += int(line.split()[1])
    return total_kb / 1024.0


def _percentile(values: list[float], fraction: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


@dataclass
class Stream:
    """What the WebSocket client saw: probe latencies and fleet positions per badge."""

    probe_prefix: str
    fleet_prefix: str
    # Per probe badge, its posted uplinks not yet seen on the socket: (t0, end_s, sent, measured).
    pending: dict[str, list[tuple[float, float, float, bool]]] = field(default_factory=dict)
    probe_positions: int = 0
    probe_latencies_ms: list[float] = field(default_factory=list)
    fleet_positions: Counter[str] = field(default_factory=Counter)

    def on_message(self, text: str) -> None:
        now = time.perf_counter()
        message = json.loads(text)
        badge = str(message.get("badge") or "")
        if message.get("type") != "position":
            return
        point_s = datetime.fromisoformat(message["time"]).timestamp()
        if badge.startswith(self.probe_prefix):
            # The uplink whose span holds the position's time (its newest point).
            for index, (t0, end_s, sent, measured) in enumerate(self.pending.get(badge, [])):
                if t0 - 1.0 <= point_s <= end_s + 1.0:
                    self.probe_positions += 1
                    if measured:
                        self.probe_latencies_ms.append(1000.0 * (now - sent))
                    del self.pending[badge][index]
                    break
        elif badge.startswith(self.fleet_prefix):
            self.fleet_positions[badge] += 1


async def _listen(ws_url: str, token: str, stream: Stream, connected: asyncio.Event) -> None:
    import websockets

    async with websockets.connect(ws_url, additional_headers={"Authorization": f"Bearer {token}"},
                                  max_queue=None) as socket:
        connected.set()
        async for text in socket:
            stream.on_message(str(text))


@dataclass
class Probes:
    """``count`` badges of a fleet of their own, one uplink each per ``period_s``, posted here."""

    base_url: str
    token: str
    count: int
    period_s: float
    duration_s: float
    prefix: str = field(default_factory=lambda: secrets.token_hex(5))
    acknowledged: int = 0
    failed: Counter[str] = field(default_factory=Counter)
    ack_ms: list[float] = field(default_factory=list)

    def schedule(self) -> list[list[Any]]:
        from app.cli.simulate import SimulateOptions, fleet_schedule

        self.options = SimulateOptions(url=self.base_url, token=self.token, badges=self.count,
                                       period_s=self.period_s, duration_s=self.duration_s + self.period_s,
                                       walks=min(self.count, 8), dev_eui_prefix=self.prefix)
        self.run_start_s = int(time.time())
        return fleet_schedule(self.options, self.run_start_s)

    async def post(self, client: Any, stream: Stream, badge: int, uplink: Any, *, measured: bool = True) -> None:
        from app.cli.simulate import NETWORK_PATHS, webhook_body
        from ingest.codec import decode_uplink

        dev_eui = self.options.dev_eui(badge)
        body = webhook_body(self.options, dev_eui, uplink)
        decoded = decode_uplink(uplink.payload)
        sent = time.perf_counter()
        stream.pending.setdefault(dev_eui, []).append((decoded.t0, decoded.end_s, sent, measured))
        try:
            response = await client.post(NETWORK_PATHS["tts"], content=body)
        except Exception as error:  # noqa: BLE001 - every failure is a figure here
            self.failed[type(error).__name__] += 1
            return
        if response.status_code != 200:
            self.failed[str(response.status_code)] += 1
            return
        self.acknowledged += 1
        self.ack_ms.append(1000.0 * (time.perf_counter() - sent))

    async def run_badge(self, client: Any, stream: Stream, badge: int, uplinks: list[Any],
                        started: float, until: float) -> None:
        for uplink in uplinks:
            due = started + uplink.due_s
            if due > until:
                return
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            await self.post(client, stream, badge, uplink)


def _server_env(database_url: str, token: str, operator: str, redis_url: str | None) -> dict[str, str]:
    from app.cli.simulate import SIMULATE_ORIGIN

    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("BADGETRACK_", "PROMETHEUS_")) and k != "DATABASE_URL"}
    env.update(DATABASE_URL=database_url, BADGETRACK_INGEST_TOKEN=token, BADGETRACK_OPERATOR_TOKEN=operator,
               BADGETRACK_ORIGIN=f"{SIMULATE_ORIGIN[0]},{SIMULATE_ORIGIN[1]}", BADGETRACK_LOG_LEVEL="WARNING")
    if redis_url:
        env.update(BADGETRACK_REDIS_URL=redis_url, BADGETRACK_REDIS_CHANNEL=f"badgetrack:soak:{secrets.token_hex(6)}")
    return env


async def _wait_ready(base_url: str, server: subprocess.Popen[bytes], workers: int) -> None:
    import httpx

    deadline = time.monotonic() + 120
    async with httpx.AsyncClient(base_url=base_url, timeout=5) as client:
        while True:
            try:
                if (await client.get("/readyz")).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the soak server did not start")
            await asyncio.sleep(0.25)
    # Every worker up (each answers /readyz once started): the process tree stops growing.
    previous = -1.0
    for _ in range(40):
        await asyncio.sleep(0.5)
        now = rss_mb(server.pid)
        if abs(now - previous) < 1.0:
            break
        previous = now


async def soak(args: argparse.Namespace, database_url: str) -> dict[str, Any]:
    import httpx

    token, operator = secrets.token_urlsafe(16), secrets.token_urlsafe(16)
    redis_url = None if args.redis_url == "none" else args.redis_url
    port = args.port
    base_url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port),
                               "--workers", str(args.workers)], cwd=REPO,
                              env=_server_env(database_url, token, operator, redis_url))
    figures: dict[str, Any] = {"workers": args.workers, "redis": bool(redis_url)}
    try:
        await _wait_ready(base_url, server, args.workers)
        figures["idle_cold_mb"] = rss_mb(server.pid)
        probes = Probes(base_url, token, args.probes, args.probe_period_s, args.duration_s)
        probe_schedule = probes.schedule()
        fleet_prefix = secrets.token_hex(5)
        stream = Stream(probe_prefix=probes.prefix, fleet_prefix=fleet_prefix)
        connected = asyncio.Event()
        ws_url = base_url.replace("http://", "ws://") + "/api/v1/live"
        listener = asyncio.create_task(_listen(ws_url, operator, stream, connected))
        await asyncio.wait_for(connected.wait(), 30)
        limits = httpx.Limits(max_connections=args.probes, max_keepalive_connections=args.probes)
        headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        async with httpx.AsyncClient(base_url=base_url, headers=headers, limits=limits, timeout=30) as client:
            # Warm-up: every probe's first uplink, at once (several connections: every worker).
            await asyncio.gather(*(probes.post(client, stream, b, uplinks[0], measured=False)
                                   for b, uplinks in enumerate(probe_schedule)))
            await asyncio.sleep(2.0)
            figures["idle_warm_mb"] = rss_mb(server.pid)
            figures["probe_warmup_acknowledged"] = probes.acknowledged
            simulate = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "app.cli", "simulate", "--url", base_url, "--token", token,
                "--badges", str(args.badges), "--period-s", str(args.period_s), "--duration-s", str(args.duration_s),
                "--connections", str(args.connections), "--dev-eui-prefix", fleet_prefix, "--json",
                cwd=REPO, stdout=asyncio.subprocess.PIPE, env={k: v for k, v in os.environ.items()
                                                               if not k.startswith("BADGETRACK_")})
            started = time.monotonic() - (time.time() - probes.run_start_s)
            until = time.monotonic() + args.duration_s
            probing = asyncio.gather(*(probes.run_badge(client, stream, b, uplinks[1:], started, until)
                                       for b, uplinks in enumerate(probe_schedule)))
            memory: list[tuple[float, float]] = []
            communicate = asyncio.create_task(simulate.communicate())
            t0 = time.monotonic()
            while not communicate.done():
                await asyncio.wait([communicate], timeout=args.memory_every_s)
                memory.append((time.monotonic() - t0, rss_mb(server.pid)))
                if time.monotonic() - t0 > args.duration_s + args.period_s and simulate.returncode is None:
                    # A server slower than the schedule would stretch the run: the soak lasts its
                    # duration; what simulate could not send by then it reports as unsent.
                    with contextlib.suppress(ProcessLookupError):
                        simulate.send_signal(signal.SIGINT)
            stdout, _ = communicate.result()
            probing.cancel()  # the probes' schedule ends with the fleet's
            with contextlib.suppress(asyncio.CancelledError):
                await probing
        await asyncio.sleep(3.0)  # the last positions through Redis to the socket
        figures["loaded_end_mb"] = rss_mb(server.pid)
        figures["loaded_peak_mb"] = max(mb for _, mb in memory)
        figures["memory_samples"] = memory
        listener.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await listener
        figures["simulate_returncode"] = simulate.returncode
        figures["simulate"] = json.loads(stdout.decode().strip().splitlines()[-1])
        figures["probes"] = {"acknowledged": probes.acknowledged, "failed": dict(probes.failed),
                             "positions": stream.probe_positions, "latencies_ms": stream.probe_latencies_ms,
                             "ack_ms": probes.ack_ms}
        figures["fleet_prefix"], figures["probe_prefix"] = fleet_prefix, probes.prefix
        figures["fleet_positions"] = sum(stream.fleet_positions.values())
        figures["fleet_badges_seen"] = len(stream.fleet_positions)
        figures["server_alive"] = server.poll() is None
        scrape = httpx.get(f"{base_url}/metrics", timeout=30).text  # any worker answers for all of them
        figures["live_dropped"] = sum(float(line.split()[-1]) for line in scrape.splitlines()
                                      if line.startswith("badgetrack_live_messages_dropped_total"))
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()
    return figures


def _stored(database_url: str, prefixes: list[str]) -> tuple[Counter[str], list[int]]:
    """(stored uplinks by status, plus ``__duplicate_keys__``; per DevEUI prefix, its uplinks that
    produced track points: the position messages the stream owes the client, all in order)."""
    from sqlalchemy import func, select

    from app.db.engine import make_engine, make_session_factory
    from app.db.models import Badge, TrackChunk, Uplink

    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            rows = session.execute(select(Uplink.status, func.count()).group_by(Uplink.status)).all()
            duplicates = session.scalar(select(func.count()).select_from(
                select(Uplink.dedup_key).group_by(Uplink.dedup_key).having(func.count() > 1).subquery()))
            owed = [int(session.scalar(
                select(func.count()).select_from(TrackChunk).join(Badge, Badge.id == TrackChunk.badge_id)
                .where(Badge.dev_eui.startswith(prefix), TrackChunk.n_points > 0)) or 0) for prefix in prefixes]
    finally:
        engine.dispose()
    counts = Counter({str(status): int(count) for status, count in rows})
    counts["__duplicate_keys__"] = int(duplicates or 0)
    return counts, owed


def report(args: argparse.Namespace, figures: dict[str, Any], stored: Counter[str], load: list[float]) -> bool:
    summary, probes = figures["simulate"], figures["probes"]
    duplicates = stored.pop("__duplicate_keys__")
    stored_total = sum(stored.values())
    acknowledged = summary["acknowledged"] + probes["acknowledged"]
    sent = summary["sent"] + probes["acknowledged"] + sum(probes["failed"].values())
    failures = Counter(summary["failures"]) + Counter(probes["failed"])
    five_xx = sum(n for status, n in failures.items() if status.startswith("5"))
    latencies = probes["latencies_ms"]
    p50, p99 = _percentile(latencies, 0.50), _percentile(latencies, 0.99)
    growth_mb = figures["loaded_end_mb"] - figures["idle_warm_mb"]
    peak_growth_mb = figures["loaded_peak_mb"] - figures["idle_warm_mb"]
    owed = figures["fleet_positions_owed"]
    unsent = summary["scheduled"] - summary["sent"]
    # By counts: every acknowledged uplink stored (a request answered 5xx may have been stored
    # all the same, committed after its deadline answer; a network server's retry of it is then
    # a duplicate), nothing stored that was not sent, nothing twice. Per uplink and badge order:
    # tests/e2e/test_simulate.py.
    intact = acknowledged <= stored_total <= sent and duplicates == 0
    rows = [
        ("nothing lost",
         f"{summary['sent']}/{summary['scheduled']} sent, {summary['acknowledged']} + {probes['acknowledged']} probe "
         f"acknowledged, {stored_total} stored {dict(stored)} (acknowledged + {stored_total - acknowledged} of "
         f"the {sum(failures.values())} failed), {duplicates} stored twice; failed {dict(failures) or 0}",
         "every acknowledged uplink stored once, no 5xx",
         intact and five_xx == 0 and not failures and figures["server_alive"]),
        ("live stream keeps up",
         f"probe webhook-to-WebSocket p50 {p50:.1f} ms, p99 {p99:.1f} ms (n={len(latencies)}; "
         f"{probes['positions']} of {figures['probe_positions_owed']} probe positions arrived); "
         f"fleet positions received {figures['fleet_positions']} of the {owed} its uplinks with track "
         f"points owe ({figures['fleet_badges_seen']} badges; the server dropped "
         f"{figures['live_dropped']:.0f} to this client lagging)", f"p99 < {LATENCY_GOAL_MS:.0f} ms, every position",
         p99 < LATENCY_GOAL_MS and bool(latencies) and figures["fleet_positions"] == owed
         and probes["positions"] == figures["probe_positions_owed"]),
        ("memory",
         f"idle {figures['idle_warm_mb']:.0f} MB (cold {figures['idle_cold_mb']:.0f}), with the fleet "
         f"{figures['loaded_end_mb']:.0f} MB at the end (peak {figures['loaded_peak_mb']:.0f}): "
         f"+{growth_mb:.0f} MB (peak +{peak_growth_mb:.0f})",
         f"< +{MEMORY_GOAL_MB:.0f} MB", max(growth_mb, peak_growth_mb) < MEMORY_GOAL_MB),
        ("load delivered on time",
         f"{summary['sent']} of {summary['scheduled']} scheduled uplinks sent ({unsent} unsent when the run "
         f"ended), {summary['rate']:.1f} uplinks/s over {summary['elapsed_s']:.0f} s, webhook p50 "
         f"{summary['p50_ms']} ms, p99 {summary['p99_ms']} ms",
         "every uplink sent on schedule", unsent == 0),
    ]
    print(f"\nbench/soak.py: {args.badges} badges at {args.period_s:g} s for {args.duration_s:g} s "
          f"({args.badges / args.period_s:.0f} uplinks/s nominal, {summary['scheduled'] / args.duration_s:.0f}/s "
          f"scheduled with the fixes' uplinks), serve --workers {figures['workers']}"
          f"{' + Redis' if figures['redis'] else ''} on PostgreSQL, {args.probes} probes at {args.probe_period_s:g} s; "
          f"{os.cpu_count()} CPUs, load average {load[0]:.1f} at start, {os.getloadavg()[0]:.1f} at the end")
    print("\n| goal | measured | target | verdict |\n|---|---|---|---|")
    for goal, measured, target, ok in rows:
        print(f"| {goal} | {measured} | {target} | {'PASS' if ok else 'FAIL'} |")
    print("server RSS MB over the run (s: MB): " + ", ".join(
        f"{t:.0f}: {mb:.0f}" for t, mb in figures["memory_samples"][:: max(1, len(figures["memory_samples"]) // 12)]))
    return all(row[3] for row in rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--database-url", default=os.environ.get("BENCH_DATABASE_URL"),
                        help="PostgreSQL admin URL (a fresh database is made there and dropped after)")
    parser.add_argument("--badges", type=int, default=10_000)
    parser.add_argument("--period-s", type=float, default=30.0)
    parser.add_argument("--duration-s", type=float, default=600.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/0", help="'none': no Redis")
    parser.add_argument("--connections", type=int, default=64, help="badgetrack simulate's HTTP connections")
    parser.add_argument("--probes", type=int, default=20)
    parser.add_argument("--probe-period-s", type=float, default=10.0)
    parser.add_argument("--memory-every-s", type=float, default=5.0)
    parser.add_argument("--port", type=int, default=0, help="server port (default: a free one)")
    args = parser.parse_args()
    if not args.database_url or not args.database_url.startswith("postgresql"):
        raise SystemExit("--database-url (a PostgreSQL admin URL) is required")
    if not args.port:
        from tests.live_server import free_port

        args.port = free_port()
    from tests.databases import fresh_postgres_database

    load = list(os.getloadavg())
    with fresh_postgres_database(args.database_url, prefix="bt_bench_soak") as url:
        figures = asyncio.run(soak(args, url))
        stored, (figures["fleet_positions_owed"], figures["probe_positions_owed"]) = _stored(
            url, [figures["fleet_prefix"], figures["probe_prefix"]])
    ok = report(args, figures, stored, load)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
