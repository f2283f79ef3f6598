"""``badgetrack simulate``: a load generator a user points at any deployment.

It posts what a network server would: simulated walks (``fusion.simulator``), encoded with the
protocol codec, wrapped in The Things Stack v3 webhook bodies or ChirpStack v4 ``up`` events
(the same builders the tests use, ``ingest.ttn`` / ``ingest.chirpstack``), with the given bearer
token. Nothing about the target is assumed beyond the HTTP contract, so the figures are those of
the deployment as its network servers see it.

Badge time is wall time (less the seconds the schedule took to prepare): each badge walks from
the start of the run, sends an uplink every ``--period-s`` and posts it when its last segment
ends (the badges' phases are spread evenly over one period, as a real fleet's are; a GNSS fix
goes up at once, in an uplink of its own, so a fleet "at 30 s" sends somewhat more than one
uplink per badge per 30 s). A badge takes a fix in each of its first uplinks (its start-up), then
one every 8 periods, on a fix phase of its own (badge b: the first of those fixes 1 + b mod 8
periods after the start-up's), so the fleet's sparse fixes are spread over the whole 8 periods, as
a real fleet's GNSS schedules are, not all due in the same period. Each badge has at most one
request in flight and sends its next uplink only once the previous one is answered, so per-badge
order holds at any concurrency, as it does for a network server's per-device queue. A badge due
takes whichever of the ``--connections`` is free (app/cli/load_client.py), so a connection that
answers slowly (the busier of a deployment's workers) holds up one request, not a share of the
fleet.
``--rate`` caps the total send rate; when the target answers slower than the schedule asks, the
badges fall behind and the progress line says so. SIGINT (Ctrl-C) or SIGTERM stops a run early:
the requests in flight are answered, then the summary counts what was not sent.

The walks are simulated ahead of time for a few template badges (``--walks``, rounded up to a
multiple of the 8 fix phases: template t has fix phase t mod 8) and badge b replays template
b mod that count, shifted in time by its phase: simulating 10,000 walks would take longer than
the run.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import math
import secrets
import signal
import statistics
import sys
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Literal, TextIO

from app.cli.load_client import Connection, LoadClientError, Target

if TYPE_CHECKING:
    from fusion.uplink import Uplink

Network = Literal["tts", "chirpstack"]
NETWORK_PATHS: dict[str, str] = {"tts": "/api/v1/ingest/ttn", "chirpstack": "/api/v1/ingest/chirpstack?event=up"}
SIMULATE_APPLICATION_ID = "badgetrack-simulate"
# The fleet's facility (fleet_scenario walks within +-150 m of it): the demo's origin.
SIMULATE_ORIGIN: tuple[float, float] = (-27.6008, -48.5187)
# A GNSS fix in each of the first uplinks (the badge's start-up), then in about one of eight, the
# first of those 1..8 periods after the start-up's, by badge (its fix phase: fix_phase_periods).
START_UP_FIXES = 3
_FIX_EVERY_UPLINKS = 8


def fix_phase_periods(badge: int) -> int:
    """Periods from badge ``badge``'s last start-up fix to its first sparse one (1.._FIX_EVERY_UPLINKS).
    The same for every badge would align the whole fleet's fix uplinks, the heavier ones, in one
    period out of every eight: a burst of twice the mean rate no real fleet sends."""
    return 1 + badge % _FIX_EVERY_UPLINKS


def template_count(options: SimulateOptions) -> int:
    """Walks simulated: ``--walks`` rounded up to a multiple of the fix phases (so that template
    ``badge mod count`` has the badge's fix phase), at most one per badge."""
    return min(options.badges, -(-options.walks // _FIX_EVERY_UPLINKS) * _FIX_EVERY_UPLINKS)


@dataclass(frozen=True, slots=True)
class SimulateOptions:
    url: str
    token: str
    badges: int = 100
    period_s: float = 30.0
    duration_s: float = 60.0
    network: Network = "tts"
    rate: float | None = None  # total uplinks/s cap; None: the schedule's badges / period_s
    connections: int = 64
    walks: int = 32
    seed: int = 0
    timeout_s: float = 30.0
    dev_eui_prefix: str = field(default_factory=lambda: secrets.token_hex(5))

    def __post_init__(self) -> None:
        if self.badges < 1 or self.badges > 16**6:
            raise ValueError(f"--badges must be 1..{16**6}")
        if self.period_s < 1.0 or self.duration_s <= 0:
            raise ValueError("--period-s must be at least 1 and --duration-s positive")
        if self.rate is not None and self.rate <= 0:
            raise ValueError("--rate must be positive")
        if self.connections < 1 or self.walks < 1:
            raise ValueError("--connections and --walks must be at least 1")
        if self.network not in NETWORK_PATHS:
            raise ValueError(f"--network must be one of {', '.join(NETWORK_PATHS)}")
        if len(self.dev_eui_prefix) != 10 or any(c not in "0123456789abcdef" for c in self.dev_eui_prefix):
            raise ValueError("the DevEUI prefix must be 10 lower-case hex digits")

    def dev_eui(self, badge: int) -> str:
        return f"{self.dev_eui_prefix}{badge:06x}"


@dataclass(frozen=True, slots=True)
class ScheduledUplink:
    """One uplink of one badge: when to post it (seconds from the run start) and its payload, the
    template walk's uplink shifted by ``shift_s`` and encoded when asked for: a fleet of 10,000
    badges holds a quarter of a million of these, and encoding them all up front took longer
    than the run's first period."""

    due_s: float
    f_cnt: int
    template: Uplink
    shift_s: int

    @property
    def payload(self) -> bytes:
        from ingest.codec import encode_uplink

        return encode_uplink(dataclasses.replace(self.template, t0=self.template.t0 + self.shift_s))


def fleet_schedule(options: SimulateOptions, run_start_s: int) -> list[list[ScheduledUplink]]:
    """Every badge's uplinks due within the run (Unix time ``run_start_s`` on), in order. The walks
    start one period before the run, so the fleet's first uplinks are due in its first period."""
    from fusion.geodesy import LocalFrame
    from fusion.simulator import Phase, fleet_scenario, simulate

    frame = LocalFrame(*SIMULATE_ORIGIN)
    walk_s = options.duration_s + 2 * options.period_s + 60.0  # room for every badge's phase shift
    start_time_s = run_start_s - math.ceil(options.period_s)
    templates = []
    start_up_s = START_UP_FIXES * options.period_s
    for index in range(template_count(options)):
        first_sparse_s = fix_phase_periods(index) * options.period_s  # one fix at the start-up's end + this
        scenario = dataclasses.replace(
            fleet_scenario(index, walk_s),
            uplink_schedule=(Phase(math.inf, options.period_s),),
            fix_schedule=(Phase(start_up_s, options.period_s), Phase(start_up_s + first_sparse_s, first_sparse_s),
                          Phase(math.inf, _FIX_EVERY_UPLINKS * options.period_s)),
        )
        templates.append(simulate(scenario, options.seed + index, start_time_s=start_time_s, frame=frame).uplinks)
    schedule = []
    for badge in range(options.badges):
        phase_s = options.period_s * badge / options.badges  # spread evenly over one period
        shift_s = int(phase_s)
        uplinks = []
        for f_cnt, uplink in enumerate(templates[badge % len(templates)]):
            due_s = uplink.end_s + phase_s - run_start_s
            if due_s > options.duration_s:
                break
            uplinks.append(ScheduledUplink(due_s, f_cnt, uplink, shift_s))
        schedule.append(uplinks)
    return schedule


def webhook_body(options: SimulateOptions, dev_eui: str, uplink: ScheduledUplink) -> bytes:
    from ingest.chirpstack import chirpstack_up_body
    from ingest.ttn import ttn_uplink_body

    now = datetime.now(UTC)
    if options.network == "tts":
        body = ttn_uplink_body(dev_eui=dev_eui, f_cnt=uplink.f_cnt, payload=uplink.payload, received_at=now,
                               application_id=SIMULATE_APPLICATION_ID)
    else:
        body = chirpstack_up_body(dev_eui=dev_eui, f_cnt=uplink.f_cnt, payload=uplink.payload, received_at=now)
    return json.dumps(body, separators=(",", ":")).encode()


class Tally:
    """What the run has done so far; the progress line and the summary read it."""

    def __init__(self) -> None:
        self.sent = 0
        self.acknowledged = 0
        self.failed = 0
        self.in_flight = 0
        self.behind_s = 0.0  # how late the latest send was against its badge's schedule
        self.statuses: Counter[str] = Counter()
        self.failures: Counter[str] = Counter()
        self.latencies_s: list[float] = []

    def record(self, latency_s: float, outcome: str, acknowledged: bool) -> None:
        self.latencies_s.append(latency_s)
        if acknowledged:
            self.acknowledged += 1
            self.statuses[outcome] += 1
        else:
            self.failed += 1
            self.failures[outcome] += 1


def _percentile_ms(values: Sequence[float], fraction: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return 1000.0 * ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


class RateLimit:
    """At most ``rate`` sends per second in total (slots handed out in order); None: no cap."""

    def __init__(self, rate: float | None) -> None:
        self._interval_s = 1.0 / rate if rate else 0.0
        self._next_s = 0.0

    async def wait(self) -> None:
        if not self._interval_s:
            return
        now = time.monotonic()
        slot = max(now, self._next_s)
        self._next_s = slot + self._interval_s
        if slot > now:
            await asyncio.sleep(slot - now)


class _Pool:
    """The ``--connections`` HTTP connections, each used by one request at a time. A badge due
    takes an idle one, else waits for the next one freed, handed to the waiters in the order
    they asked (a badge that has just posted and is still behind asks again at the back: no
    badge catches up at the others' expense). O(1) each: thousands of badges due at once while
    the target lags is the normal case of a load test. Not a connection per group of badges:
    badges pinned to connection b mod N queue behind each other, so those whose connection the
    slower of a deployment's workers accepted fall behind alone (the soak of 2026-12-18 16:33 UTC:
    badges up to 133 s late while the whole schedule was still sent on time)."""

    def __init__(self, connections: list[Connection]) -> None:
        self.connections = connections
        self._idle: deque[Connection] = deque(connections)
        self._waiters: deque[asyncio.Future[Connection]] = deque()

    @contextlib.asynccontextmanager
    async def take(self) -> AsyncIterator[Connection]:
        if self._idle:  # (never while badges wait: a freed connection goes to the first of them)
            connection = self._idle.popleft()
        else:
            waiter: asyncio.Future[Connection] = asyncio.get_running_loop().create_future()
            self._waiters.append(waiter)
            try:
                connection = await waiter
            except asyncio.CancelledError:
                if waiter.done() and not waiter.cancelled():
                    self._free(waiter.result())  # handed over as this badge was cancelled
                raise
        try:
            yield connection
        finally:
            self._free(connection)

    def _free(self, connection: Connection) -> None:
        while self._waiters:
            waiter = self._waiters.popleft()
            if not waiter.done():
                waiter.set_result(connection)
                return
        self._idle.append(connection)


async def _badge(pool: _Pool, options: SimulateOptions, badge: int, uplinks: list[ScheduledUplink],
                 started: float, limit: RateLimit, tally: Tally, stop: asyncio.Event) -> None:
    dev_eui = options.dev_eui(badge)
    path = NETWORK_PATHS[options.network]
    for uplink in uplinks:
        delay_s = started + uplink.due_s - time.monotonic()
        if delay_s > 0:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), delay_s)
        if stop.is_set():
            return
        await limit.wait()
        async with pool.take() as connection:
            if stop.is_set():
                return  # stopped while waiting for a connection: this one stays unsent
            await _post(connection, path, webhook_body(options, dev_eui, uplink), tally,
                        behind_s=time.monotonic() - started - uplink.due_s)


async def _post(connection: Connection, path: str, body: bytes, tally: Tally, *, behind_s: float) -> None:
    """One request, on the caller's connection (held)."""
    tally.behind_s = max(0.0, behind_s)
    tally.sent += 1
    tally.in_flight += 1
    sent_at = time.perf_counter()
    try:
        status, content = await connection.post(path, body)
    except LoadClientError as error:
        tally.record(time.perf_counter() - sent_at, type(error).__name__, False)
    else:
        latency_s = time.perf_counter() - sent_at
        if 200 <= status < 300:
            try:
                outcome = str(json.loads(content).get("status", "ok"))
            except (ValueError, AttributeError):
                outcome = "ok"
            tally.record(latency_s, outcome, True)
        else:
            tally.record(latency_s, str(status), False)
    finally:
        tally.in_flight -= 1


class ProgressLine:
    """The live display on stderr: one redrawn line on a terminal, a line every few seconds otherwise."""

    def __init__(self, stream: TextIO, tally: Tally, duration_s: float) -> None:
        self._stream = stream
        self._tally = tally
        self._duration_s = duration_s
        self._tty = stream.isatty()
        self._mark = (time.monotonic(), 0, 0)  # time, sent, latencies seen at the last draw

    @property
    def interval_s(self) -> float:
        return 0.5 if self._tty else 5.0

    def draw(self, elapsed_s: float) -> None:
        tally = self._tally
        now = time.monotonic()
        then, sent_then, seen_then = self._mark
        window = tally.latencies_s[seen_then:]
        rate = (tally.sent - sent_then) / max(now - then, 1e-9)
        self._mark = (now, tally.sent, len(tally.latencies_s))
        text = (f"simulate {elapsed_s:5.0f}/{self._duration_s:.0f}s  sent {tally.sent}  acked {tally.acknowledged}  "
                f"failed {tally.failed}  in flight {tally.in_flight}  rate {rate:6.1f}/s  "
                f"p50 {_percentile_ms(window, 0.5):6.1f} ms  p99 {_percentile_ms(window, 0.99):6.1f} ms")
        if tally.behind_s > 1.0:
            text += f"  behind {tally.behind_s:.0f}s"
        self._stream.write(("\r" + text + "\x1b[K") if self._tty else text + "\n")
        self._stream.flush()

    def close(self) -> None:
        if self._tty:
            self._stream.write("\n")
            self._stream.flush()


async def run_load(options: SimulateOptions, progress: TextIO | None = None, *,
                   stop_on_signals: bool = False) -> dict[str, Any]:
    """Run the fleet against ``options.url``; returns the summary (also what ``--json`` prints).
    ``stop_on_signals``: SIGINT / SIGTERM stop sending (the requests in flight are answered),
    and the summary says so (``stopped``; what was not sent counts as unsent)."""
    run_start_s = int(time.time())
    schedule = fleet_schedule(options, run_start_s)
    tally = Tally()
    line = ProgressLine(progress, tally, options.duration_s) if progress is not None else None
    target = Target.parse(options.url)
    headers = {"Authorization": f"Bearer {options.token}", "Content-Type": "application/json",
               "User-Agent": "badgetrack-simulate"}
    # The schedule's time 0 is now, when sending starts, not run_start_s: what preparing the
    # schedule took (seconds, for 10,000 badges) would otherwise fall due at once, as a burst no
    # real fleet sends. Badge time trails wall time by that much, which nothing relies on.
    started = time.monotonic()
    limit = RateLimit(options.rate)
    stop = asyncio.Event()
    signals = (signal.SIGINT, signal.SIGTERM) if stop_on_signals else ()
    for number in signals:
        asyncio.get_running_loop().add_signal_handler(number, stop.set)
    pool = _Pool([Connection(target, headers, options.timeout_s)
                  for _ in range(min(options.connections, options.badges))])
    try:
        badges = asyncio.gather(*(
            _badge(pool, options, badge, uplinks, started, limit, tally, stop)
            for badge, uplinks in enumerate(schedule)
        ))
        while line is not None and not badges.done():
            await asyncio.wait([badges], timeout=line.interval_s)
            line.draw(time.monotonic() - started)
        await badges
    finally:
        for connection in pool.connections:
            connection.close()
        for number in signals:
            asyncio.get_running_loop().remove_signal_handler(number)
    elapsed_s = time.monotonic() - started
    if line is not None:
        line.close()
    latencies = tally.latencies_s
    return {
        "url": options.url,
        "network": options.network,
        "badges": options.badges,
        "period_s": options.period_s,
        "duration_s": options.duration_s,
        "dev_eui_prefix": options.dev_eui_prefix,
        "scheduled": sum(len(uplinks) for uplinks in schedule),
        "stopped": stop.is_set(),
        "sent": tally.sent,
        "acknowledged": tally.acknowledged,
        "failed": tally.failed,
        "statuses": dict(tally.statuses),
        "failures": dict(tally.failures),
        "elapsed_s": round(elapsed_s, 3),
        "rate": round(tally.sent / elapsed_s, 1) if elapsed_s > 0 else 0.0,
        "p50_ms": round(statistics.median(latencies) * 1000.0, 2) if latencies else None,
        "p99_ms": round(_percentile_ms(latencies, 0.99), 2) if latencies else None,
    }


def _write_summary(stream: TextIO, summary: dict[str, Any]) -> None:
    lines = [
        f"badgetrack simulate: {summary['badges']} badges, one uplink per {summary['period_s']:g} s, "
        f"{summary['elapsed_s']:.1f} s against {summary['url']} ({summary['network']})",
        f"  sent          {summary['sent']} of {summary['scheduled']} scheduled"
        + (" (stopped by a signal)" if summary["stopped"] else ""),
        f"  acknowledged  {summary['acknowledged']}  {summary['statuses']}",
        f"  failed        {summary['failed']}  {summary['failures'] or ''}".rstrip(),
        f"  rate          {summary['rate']:.1f} uplinks/s",
        f"  latency       p50 {summary['p50_ms']} ms, p99 {summary['p99_ms']} ms",
        f"  DevEUIs       {summary['dev_eui_prefix']}000000 ... (prefix {summary['dev_eui_prefix']})",
    ]
    stream.write("\n".join(lines) + "\n")
    stream.flush()


def register(subparsers: Any) -> None:
    """Add ``simulate`` to the ``badgetrack`` sub-commands (app.cli.main)."""
    simulate = subparsers.add_parser("simulate", help="post simulated badges' webhooks to a deployment (load test)")
    simulate.add_argument("--url", required=True, help="base URL of the deployment, e.g. https://badges.example.com")
    simulate.add_argument("--token", required=True, help="an ingest API key of the deployment")
    simulate.add_argument("--badges", type=int, default=100, help="simulated badges (default 100)")
    simulate.add_argument("--period-s", type=float, default=30.0, help="seconds between a badge's uplinks")
    simulate.add_argument("--duration-s", type=float, default=60.0, help="length of the run, seconds")
    simulate.add_argument("--network", choices=sorted(NETWORK_PATHS), default="tts",
                          help="webhook format: The Things Stack (tts) or ChirpStack (default tts)")
    simulate.add_argument("--rate", type=float, help="cap on the total uplinks/s (default: no cap)")
    simulate.add_argument("--connections", type=int, default=64, help="HTTP connections at most (default 64)")
    simulate.add_argument("--walks", type=int, default=32,
                          help="distinct simulated walks the badges replay (rounded up to a multiple of 8)")
    simulate.add_argument("--seed", type=int, default=0, help="first simulator seed")
    simulate.add_argument("--dev-eui-prefix", help="10 hex digits the DevEUIs start with (default: random)")
    simulate.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    simulate.add_argument("--quiet", action="store_true", help="no progress display")
    simulate.set_defaults(handler=_cmd_simulate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    try:
        options = SimulateOptions(
            url=args.url, token=args.token, badges=args.badges, period_s=args.period_s,
            duration_s=args.duration_s, network=args.network, rate=args.rate, connections=args.connections,
            walks=args.walks, seed=args.seed,
            **({"dev_eui_prefix": args.dev_eui_prefix.lower()} if args.dev_eui_prefix else {}),
        )
    except ValueError as exc:
        sys.stderr.write(f"badgetrack simulate: {exc}\n")
        return 2
    summary = asyncio.run(run_load(options, progress=None if args.quiet else sys.stderr, stop_on_signals=True))
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        _write_summary(sys.stdout, summary)
    return 0 if summary["failed"] == 0 and summary["sent"] == summary["scheduled"] else 1
