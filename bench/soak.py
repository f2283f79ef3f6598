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

Every ``--memory-every-s`` it also reads, from ``/proc``, the CPU of the server tree, of the
PostgreSQL processes of its database, of Redis, of ``simulate`` and of this process, the machine's
busy share, and ``simulate``'s progress line (sent so far): the run in windows of ``--window-s``
(the probes' latencies of the window, split into webhook answer and answer-to-socket), to tell a
saturated machine from a slow stream. The whole series: ``--series-json``.

The run has two regimes, judged apart: the **start-up** (the fleet's first ``START_UP_FIXES + 1``
periods: every badge first seen in the first period, and its start-up fixes, each an uplink of its
own: about twice the steady rate) and the **steady** minutes after it. Their times count from the
fleet's first position on the socket.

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
import re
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


@dataclass(slots=True)
class ProbeUplink:
    """One probe uplink: its span (Unix s) and when (``time.perf_counter``) it was posted, answered
    2xx and seen on the socket."""

    t0: float
    end_s: float
    sent: float
    measured: bool
    acked: float | None = None
    arrived: float | None = None


@dataclass
class Stream:
    """What the WebSocket client saw: probe uplinks' arrivals and fleet positions per badge."""

    probe_prefix: str
    fleet_prefix: str
    # Per probe badge, its posted uplinks not yet seen on the socket.
    pending: dict[str, list[ProbeUplink]] = field(default_factory=dict)
    probe_uplinks: list[ProbeUplink] = field(default_factory=list)  # every one posted
    probe_positions: int = 0
    fleet_positions: Counter[str] = field(default_factory=Counter)
    fleet_total: int = 0
    fleet_first: float | None = None  # perf_counter of the fleet's first position: its time 0

    def on_message(self, text: str) -> None:
        now = time.perf_counter()
        message = json.loads(text)
        badge = str(message.get("badge") or "")
        if message.get("type") != "position":
            return
        point_s = datetime.fromisoformat(message["time"]).timestamp()
        if badge.startswith(self.probe_prefix):
            # The uplink whose span holds the position's time (its newest point).
            for index, uplink in enumerate(self.pending.get(badge, [])):
                if uplink.t0 - 1.0 <= point_s <= uplink.end_s + 1.0:
                    self.probe_positions += 1
                    uplink.arrived = now
                    del self.pending[badge][index]
                    break
        elif badge.startswith(self.fleet_prefix):
            self.fleet_positions[badge] += 1
            self.fleet_total += 1
            if self.fleet_first is None:
                self.fleet_first = now

    def probe_latencies_ms(self, start: float = -math.inf, end: float = math.inf) -> list[float]:
        """Webhook-to-WebSocket of the measured probe uplinks posted in [start, end) (perf_counter)."""
        return [1000.0 * (u.arrived - u.sent) for u in self.probe_uplinks
                if u.measured and u.arrived is not None and start <= u.sent < end]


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
        record = ProbeUplink(decoded.t0, decoded.end_s, sent, measured)
        stream.pending.setdefault(dev_eui, []).append(record)
        stream.probe_uplinks.append(record)
        try:
            response = await client.post(NETWORK_PATHS["tts"], content=body)
        except Exception as error:  # noqa: BLE001 - every failure is a figure here
            self.failed[type(error).__name__] += 1
            return
        if response.status_code != 200:
            self.failed[str(response.status_code)] += 1
            return
        self.acknowledged += 1
        record.acked = time.perf_counter()
        self.ack_ms.append(1000.0 * (record.acked - sent))

    async def run_badge(self, client: Any, stream: Stream, badge: int, uplinks: list[Any],
                        started: float, until: float) -> None:
        for uplink in uplinks:
            due = started + uplink.due_s
            if due > until:
                return
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            await self.post(client, stream, badge, uplink)


def _machine_cpu_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, all cores (``/proc/stat``; idle and
    iowait are not busy)."""
    from bench.ingest_ceiling import _CLOCK_TICKS_S

    ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    total = sum(ticks)
    return (total - ticks[3] - ticks[4]) / _CLOCK_TICKS_S, total / _CLOCK_TICKS_S


@dataclass
class Sampler:
    """Every few seconds: the server's RSS, the CPU of each party since the last sample (cores:
    CPU seconds per second), the machine's busy share, the fleet's sends so far (``simulate``'s
    progress line, parsed as it comes) and positions received. ``rows`` holds one per interval."""

    server_pid: int
    database: str
    stream: Stream
    simulate_pid: int | None = None
    fleet_sent: int = 0
    fleet_p99_ms: float = math.nan  # simulate's webhook p99 of its last progress interval
    rows: list[dict[str, float]] = field(default_factory=list)
    _last: dict[str, Any] = field(default_factory=dict)

    def _read(self) -> dict[str, Any]:
        from bench.ingest_ceiling import _postgres_cpu, _processes, _tree_cpu_s

        table = _processes()
        busy_s, total_s = _machine_cpu_s()
        own = os.times()
        simulate_s = self._last.get("simulate_s", 0.0)
        if self.simulate_pid in table:  # (once it has exited: its last reading)
            simulate_s = _tree_cpu_s(self.simulate_pid, table)
        return {"t": time.perf_counter(), "server_s": _tree_cpu_s(self.server_pid, table),
                "pg": _postgres_cpu(self.database, table), "simulate_s": simulate_s,
                "redis_s": sum(row[1] for row in table.values() if row[3].startswith("redis-server")),
                "soak_s": own.user + own.system, "busy_s": busy_s, "total_s": total_s,
                "sent": self.fleet_sent, "positions": self.stream.fleet_total,
                "probe_posts": len(self.stream.probe_uplinks)}

    def start(self) -> None:
        self._last = self._read()

    def sample(self) -> dict[str, float]:
        from bench.ingest_ceiling import _cpu_delta_s

        now, last = self._read(), self._last
        dt = max(now["t"] - last["t"], 1e-9)
        def rate(key: str) -> float:
            return float(now[key] - last[key]) / dt

        row = {"t": now["t"], "dt": dt, "rss_mb": rss_mb(self.server_pid), "server": rate("server_s"),
               "pg": _cpu_delta_s(last["pg"], now["pg"]) / dt, "redis": rate("redis_s"),
               "simulate": rate("simulate_s"), "soak": rate("soak_s"),
               "busy": (now["busy_s"] - last["busy_s"]) / max(now["total_s"] - last["total_s"], 1e-9),
               "sent_per_s": rate("sent"), "positions_per_s": rate("positions"),
               "fleet_p99_ms": self.fleet_p99_ms, "load1": os.getloadavg()[0]}
        self._last = now
        self.rows.append(row)
        return row

    async def follow(self, progress: asyncio.StreamReader) -> None:
        """``simulate``'s progress lines: echoed to stderr, its sent count and p99 kept."""
        while line := await progress.readline():
            text = line.decode(errors="replace")
            sys.stderr.write(text)
            if sent := re.search(r"\bsent (\d+)", text):
                self.fleet_sent = int(sent.group(1))
            if p99 := re.search(r"\bp99\s+(\S+) ms", text):
                with contextlib.suppress(ValueError):
                    self.fleet_p99_ms = float(p99.group(1))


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
    from sqlalchemy.engine import make_url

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
            sampler = Sampler(server.pid, make_url(database_url).database or "", stream)
            sampler.start()
            simulate = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "app.cli", "simulate", "--url", base_url, "--token", token,
                "--badges", str(args.badges), "--period-s", str(args.period_s), "--duration-s", str(args.duration_s),
                "--connections", str(args.connections), "--dev-eui-prefix", fleet_prefix, "--json",
                cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
                env={k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_")})
            sampler.simulate_pid = simulate.pid
            assert simulate.stderr is not None
            following = asyncio.create_task(sampler.follow(simulate.stderr))
            started = time.monotonic() - (time.time() - probes.run_start_s)
            until = time.monotonic() + args.duration_s
            probing = asyncio.gather(*(probes.run_badge(client, stream, b, uplinks[1:], started, until)
                                       for b, uplinks in enumerate(probe_schedule)))
            assert simulate.stdout is not None
            communicate = asyncio.create_task(simulate.stdout.read())
            t0 = time.monotonic()
            while not communicate.done():
                await asyncio.wait([communicate], timeout=args.memory_every_s)
                sampler.sample()
                if time.monotonic() - t0 > args.duration_s + args.period_s and simulate.returncode is None:
                    # A server slower than the schedule would stretch the run: the soak lasts its
                    # duration; what simulate could not send by then it reports as unsent.
                    with contextlib.suppress(ProcessLookupError):
                        simulate.send_signal(signal.SIGINT)
            stdout = communicate.result()
            await simulate.wait()
            await following
            probing.cancel()  # the probes' schedule ends with the fleet's
            with contextlib.suppress(asyncio.CancelledError):
                await probing
        await asyncio.sleep(3.0)  # the last positions through Redis to the socket
        figures["loaded_end_mb"] = rss_mb(server.pid)
        fleet_t0 = stream.fleet_first if stream.fleet_first is not None else sampler.rows[0]["t"]
        memory = [(row["t"] - fleet_t0, row["rss_mb"]) for row in sampler.rows]
        figures["loaded_peak_mb"] = max(mb for _, mb in memory)
        figures["memory_samples"] = memory
        figures["series"] = [{**row, "t": row["t"] - fleet_t0} for row in sampler.rows]
        figures["probe_uplinks"] = [
            {"sent": u.sent - fleet_t0, "ack_ms": None if u.acked is None else 1000.0 * (u.acked - u.sent),
             "socket_ms": None if u.arrived is None else 1000.0 * (u.arrived - u.sent)}
            for u in stream.probe_uplinks if u.measured]
        listener.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await listener
        figures["simulate_returncode"] = simulate.returncode
        figures["simulate"] = json.loads(stdout.decode().strip().splitlines()[-1])
        figures["probes"] = {"acknowledged": probes.acknowledged, "failed": dict(probes.failed),
                             "positions": stream.probe_positions, "latencies_ms": stream.probe_latencies_ms(),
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


def phases(period_s: float, duration_s: float) -> list[tuple[str, float, float]]:
    """(name, start s, end s) of the run's regimes, from the fleet's time 0: every badge's first
    uplink in the first period; its start-up fixes (an uplink each) up to START_UP_FIXES periods
    later (due by START_UP_FIXES periods + a few seconds: a margin of one period); then steady."""
    from app.cli.simulate import START_UP_FIXES

    first_seen_end_s = min(period_s, duration_s)
    start_up_end_s = min(duration_s, (START_UP_FIXES + 1) * period_s)
    return [("first-seen", 0.0, first_seen_end_s), ("start-up fixes", first_seen_end_s, start_up_end_s),
            ("steady", start_up_end_s, math.inf)]


def span(figures: dict[str, Any], start_s: float, end_s: float) -> dict[str, float]:
    """The run between ``start_s`` and ``end_s`` (fleet time): the probe uplinks posted in it
    (webhook-to-WebSocket p50 / p99, the webhook's answer p99 and the socket's lag after it) and
    the samples whose interval ended in it (mean rates, CPU in cores, the machine's busy share)."""
    probes = [u for u in figures["probe_uplinks"] if start_s <= u["sent"] < end_s]
    socket = [u["socket_ms"] for u in probes if u["socket_ms"] is not None]
    ack = [u["ack_ms"] for u in probes if u["ack_ms"] is not None]
    after = [u["socket_ms"] - u["ack_ms"] for u in probes if u["socket_ms"] is not None and u["ack_ms"] is not None]
    rows = [row for row in figures["series"] if start_s < row["t"] <= end_s + 1e-9 or
            (start_s == 0.0 and row["t"] <= 0.0)]
    seconds = sum(row["dt"] for row in rows)

    def mean(key: str) -> float:
        return sum(row[key] * row["dt"] for row in rows) / seconds if seconds else math.nan

    p99s = [row["fleet_p99_ms"] for row in rows if not math.isnan(row["fleet_p99_ms"])]
    return {"n": len(socket), "p50": _percentile(socket, 0.5), "p99": _percentile(socket, 0.99),
            "ack_p99": _percentile(ack, 0.99), "after_ack_p99": _percentile(after, 0.99),
            "after_ack_p50": _percentile(after, 0.5), "sent_per_s": mean("sent_per_s"),
            "fleet_p99_max": max(p99s) if p99s else math.nan, "busy": mean("busy"), "server": mean("server"),
            "pg": mean("pg"), "redis": mean("redis"), "simulate": mean("simulate"), "soak": mean("soak"),
            "load1": max((row["load1"] for row in rows), default=math.nan)}


_SPAN_HEADER = ("| {label} | probes | socket p50 / p99 ms | webhook answer p99 ms | socket after answer p50 / p99 ms "
                "| fleet sent/s | fleet webhook p99 ms (worst 5 s) | machine busy "
                "| CPU cores: server / PostgreSQL / Redis / simulate / soak | load |\n"
                "|---|---|---|---|---|---|---|---|---|---|")


def _span_row(label: str, f: dict[str, float]) -> str:
    return (f"| {label} | {f['n']} | {f['p50']:.0f} / {f['p99']:.0f} | {f['ack_p99']:.0f} | "
            f"{f['after_ack_p50']:.1f} / {f['after_ack_p99']:.1f} | {f['sent_per_s']:.0f} | {f['fleet_p99_max']:.0f} | "
            f"{100 * f['busy']:.0f} % | {f['server']:.2f} / {f['pg']:.2f} / {f['redis']:.2f} / {f['simulate']:.2f} / "
            f"{f['soak']:.2f} | {f['load1']:.1f} |")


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
    regimes = phases(args.period_s, args.duration_s)
    # Judged apart: the start-up (first-seen badges and their start-up fixes) and the steady minutes.
    judged = [("start-up", regimes[0][1], regimes[1][2], span(figures, regimes[0][1], regimes[1][2])),
              ("steady", regimes[2][1], regimes[2][2], span(figures, regimes[2][1], regimes[2][2]))]
    rows = [
        ("nothing lost",
         f"{summary['sent']}/{summary['scheduled']} sent, {summary['acknowledged']} + {probes['acknowledged']} probe "
         f"acknowledged, {stored_total} stored {dict(stored)} (acknowledged + {stored_total - acknowledged} of "
         f"the {sum(failures.values())} failed), {duplicates} stored twice; failed {dict(failures) or 0}",
         "every acknowledged uplink stored once, no 5xx",
         intact and five_xx == 0 and not failures and figures["server_alive"]),
        *(
            (f"live stream keeps up, {name} ({start:.0f}-{min(end, args.duration_s):.0f} s)",
             f"probe webhook-to-WebSocket p50 {f['p50']:.1f} ms, p99 {f['p99']:.1f} ms (n={f['n']}; fleet "
             f"{f['sent_per_s']:.0f} uplinks/s sent)", f"p99 < {LATENCY_GOAL_MS:.0f} ms",
             f["p99"] < LATENCY_GOAL_MS and f["n"] > 0)
            for name, start, end, f in judged
        ),
        ("live stream keeps up, whole run",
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
    print("\nBy regime (fleet time from its first position on the socket; the probes' figures by the time they were "
          "posted; CPU in cores, of " + f"{os.cpu_count()}):\n" + _SPAN_HEADER.format(label="regime"))
    for name, start, end in regimes:
        print(_span_row(f"{name} {start:.0f}-{min(end, args.duration_s):.0f} s", span(figures, start, end)))
    print(f"\nBy {args.window_s:g} s window:\n" + _SPAN_HEADER.format(label="window"))
    start = 0.0
    while start < args.duration_s:
        print(_span_row(f"{start:.0f}-{start + args.window_s:.0f} s", span(figures, start, start + args.window_s)))
        start += args.window_s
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
    parser.add_argument("--memory-every-s", type=float, default=5.0, help="sampling interval (memory, CPU, rates)")
    parser.add_argument("--window-s", type=float, default=30.0, help="the per-window table's window")
    parser.add_argument("--series-json", type=Path, help="write the samples and probe uplinks (fleet time) here")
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
    if args.series_json:
        args.series_json.write_text(json.dumps({key: figures[key] for key in ("series", "probe_uplinks")}))
    ok = report(args, figures, stored, load)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
