"""Ingest against the HTTP ceiling: the TTS webhook vs. an empty authenticated JSON endpoint on the
same uvicorn, driven by the same efficient client (wrk, C, with a Lua script cycling through
pre-built webhook bodies), in one run; and the webhook at fixed offered rates (open loop).

The server is ``create_app`` (what ``badgetrack serve`` runs) in a subprocess on PostgreSQL, with
one route added: ``POST /bench/empty``, which authenticates the ingest key exactly as the
webhook does (same dependency, same key cache, same middleware) and answers ``{}``. Its rate is
what this uvicorn, this client and this machine can do at all; ingest is reported as a fraction
of it. Ceiling and ingest rows alternate (ceiling, first-seen, ceiling, steady, ceiling ...), so
that a shared machine's load drifting over the run hits both alike. With ``--serve-workers 1,2``
every run is made once per worker count (``serve --workers N``: app/cli/supervisor.py), each
ingest row against the ceiling of its own worker count.

Rows:
- ``first-seen``: the first uplink of each of ``--badges`` new badges (badge row created);
- ``steady``: the next ``--uplinks-per-badge`` uplinks of those badges, interleaved (every
  badge's n-th uplink, then every badge's (n+1)-th), so a badge's uplinks are ``--badges``
  requests apart and never in flight together with ``--connections`` below that;
- ``steady at R/s offered`` (one per ``--paced-rate``): further rounds of the same badges'
  uplinks (``--paced-s`` seconds' worth) sent **open loop** on a fixed schedule, request i at
  ``t0 + i / R``, whatever the answers do; latency is counted from the *scheduled* send time, so
  a request that waits in the client (for a free connection, or for its badge's previous answer:
  per-badge order is kept, a badge never has two uplinks in flight) is charged for the wait
  (no coordinated omission). wrk's ``delay()`` cannot do that: it waits after each answer, so
  16 connections "paced" at 333/s offered about 200/s when answers took 30 ms. The client is
  app/cli/load_client.py (``badgetrack simulate``'s, about 0.2 ms of CPU per request) on an
  asyncio loop in this process, ``--paced-connections`` keep-alive connections at most. The row
  prints the rate it achieved next to the one asked for and is marked ``SCHEDULE NOT KEPT`` when
  the generator fell behind its own schedule (dispatch rate < 98 % of R, or its event loop
  > 10 ms late at p99) or ran out of connections: then the figure is the client's, not the
  server's.

Every row also gives CPU time per request (per uplink on ingest rows): utime + stime from /proc
of the server's process tree (every worker and thread) and of the PostgreSQL cluster's processes
that serve this run (the backends of the bench database plus the cluster's background processes:
checkpointer, WAL writer, ...; other databases' backends are left out, as other people's tests
use the same cluster), before and after the row. Unlike requests/s these hold on a loaded
machine, and they bound the rate: ``rate <= cores / (server + PostgreSQL CPU per uplink)``,
printed at the end for every variant.

Ingest rows also give the group commit's batches: ``batch`` is the mean number of messages one
committed batch held and ``commits/uplink`` the batches per stored uplink, both from the server's
``badgetrack_group_commit_batch_size`` histogram (``/metrics``, every worker's summed: its
``_count`` and ``_sum`` read before and after the row, outside the CPU window). At a fixed
offered rate a committer that is idle sooner takes the next message sooner: smaller batches, more
transactions, and each transaction costs PostgreSQL (and the server) a commit and its round trips.

Bodies come from ``badgetrack simulate``'s fleet (``app.cli.simulate.fleet_schedule``).

Usage::

    .venv/bin/python bench/ingest_ceiling.py --database-url postgresql+psycopg://postgres@127.0.0.1/test \
        [--badges 1000] [--uplinks-per-badge 4] [--connections 16] [--ceiling-s 5] [--repeat 1] \
        [--group-commit on] [--paced-rate 333,500] [--paced-s 6] [--serve-workers 1,2]

(also ``bench/ingest.py --modes ceiling``). Needs ``wrk`` (Debian: ``apt-get install wrk``) and
Linux's /proc (the CPU columns).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import secrets
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

EMPTY_PATH = "/bench/empty"
INGEST_PATH = "/api/v1/ingest/ttn"

# wrk: one Lua state per thread; request() hands out the bodies in order and the thread stops
# once answers + the requests it may still have in flight reach the number of bodies, so no body
# is sent twice; it then writes BENCH_DONE, on which _wrk interrupts wrk (SIGINT: wrk stops and
# reports; on its own it would sit out its -d). done() prints the figures as one JSON line.
_LUA = r"""
local bodies, n, next_index, answered, failed = {}, 0, 0, 0, 0
local limit = tonumber(os.getenv("BENCH_LIMIT") or "0")
local connections = tonumber(os.getenv("BENCH_CONNECTIONS") or "1")
for line in io.lines(os.getenv("BENCH_BODIES")) do n = n + 1; bodies[n] = line end
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
wrk.headers["Authorization"] = "Bearer " .. os.getenv("BENCH_TOKEN")
request = function()
  next_index = next_index % n + 1
  return wrk.format(nil, nil, nil, bodies[next_index])
end
response = function(status, headers, body)
  answered = answered + 1
  if status ~= 200 then failed = failed + 1 end
  if limit > 0 and answered + connections >= limit then
    local marker = io.open(os.getenv("BENCH_DONE"), "w"); marker:write("done"); marker:close()
    wrk.thread:stop()
  end
end
done = function(summary, latency, requests)
  io.write(string.format(
    '{"requests": %d, "duration_us": %d, "p50_us": %d, "p99_us": %d, "socket_errors": %d, "non_2xx": %d}\n',
    summary.requests, summary.duration, latency:percentile(50), latency:percentile(99),
    summary.errors.connect + summary.errors.read + summary.errors.write + summary.errors.timeout,
    summary.errors.status))
end
"""


def _with_empty(app: Any) -> Any:
    """``app`` plus ``POST /bench/empty``: the ingest key's authentication, then ``{}``.

    The route goes first, as the ingest routes do in ``create_app`` (routes are matched in order:
    at the end of the list it would pay ~40 us of matching that a webhook does not)."""
    from fastapi import Depends

    from app.access.auth import require_role

    async def empty() -> dict[str, Any]:
        return {}

    app.add_api_route(EMPTY_PATH, empty, methods=["POST"],
                      dependencies=[Depends(require_role("ingest", operator=False))])
    app.router.routes.insert(0, app.router.routes.pop())
    return app


def _bench_app() -> Any:
    """``badgetrack serve``'s app, from the environment, plus the empty endpoint."""
    from app.api.app import create_app
    from app.cli.main import configure_logging
    from app.settings import get_settings

    settings = get_settings()
    configure_logging(settings.log_level)
    return _with_empty(create_app(settings))


def _serve(port: int) -> None:
    """The child: the bench app on uvicorn as ``badgetrack serve`` runs it."""
    import uvicorn

    uvicorn.Server(uvicorn.Config(_bench_app(), host="127.0.0.1", port=port, log_config=None,
                                  proxy_headers=True)).run()


def _worker_with_empty(sock: socket.socket) -> None:
    """One worker of :func:`_serve_workers` (started by the supervisor of ``serve --workers N`` in
    a fresh interpreter): the bench app on the supervisor's socket."""
    from app.cli.server import run_server

    run_server(_bench_app(), drain_s=0.0, sockets=[sock])


def _serve_workers(port: int, workers: int) -> None:
    """The child: the bench app on ``workers`` workers, as ``serve --workers N`` runs them."""
    import uvicorn

    from app.cli.metrics import multiprocess_directory
    from app.cli.supervisor import Supervisor

    sock = uvicorn.Config("bench", host="127.0.0.1", port=port, log_config=None).bind_socket()
    with multiprocess_directory():
        Supervisor(sock, _worker_with_empty, workers=workers, stop_timeout_s=30.0).run()


def _client_ceilings(database_url: str, *, connections: int, seconds: float, workers: int | None) -> float:
    """What the client can do here, printed as rows: wrk, with the same script, bodies and
    connections as every other row, against (1) bench/http_responder.py, a responder that only
    answers ``{}`` (the client's own ceiling: nothing on the server side to wait for), and (2)
    unless ``workers`` is None (the ingest runs have their own), the empty endpoint on ``workers``
    uvicorn workers (the server ceiling with both cores serving). Returns (1)'s rate."""
    from sqlalchemy.engine import make_url

    from app.db.migrate import upgrade
    from tests.databases import fresh_postgres_database

    with fresh_postgres_database(database_url, prefix="bt_bench_ceiling") as url, \
            tempfile.TemporaryDirectory(prefix="bt-client-ceiling-") as tmp:
        script = Path(tmp) / "cycle.lua"
        script.write_text(_LUA)
        _, steady = _bodies(200, 1, int(time.time()))
        bodies = Path(tmp) / "steady.jsonl"
        bodies.write_bytes(b"\n".join(steady) + b"\n")
        token = secrets.token_urlsafe(16)
        port = _free_port()
        responder = subprocess.Popen([sys.executable, str(REPO / "bench" / "http_responder.py"), str(port)])
        try:
            _wait_listening(port, responder)
            _wrk(f"http://127.0.0.1:{port}/", token, bodies, script, connections=connections, limit=0, duration_s=1)
            meter = CpuMeter(responder.pid, None)
            meter.start()
            client = meter.stop(_wrk(f"http://127.0.0.1:{port}/", token, bodies, script, connections=connections,
                                     limit=0, duration_s=seconds))
            _row("client ceiling (wrk vs bench/http_responder.py)", client, None)
        finally:
            responder.send_signal(signal.SIGTERM)
            responder.wait(timeout=30)
        if workers is None:
            return float(client["rate"])
        upgrade(url)
        port = _free_port()
        server = subprocess.Popen([sys.executable, __file__, "--serve-supervised", str(port), "--workers",
                                   str(workers)], cwd=REPO, env=_server_env(url, token, "on"))
        try:
            base = f"http://127.0.0.1:{port}"
            _wait_ready(base, token, server)
            time.sleep(2.0)  # every worker up, not just the first
            _wrk(base + EMPTY_PATH, token, bodies, script, connections=connections, limit=0, duration_s=2)
            meter = CpuMeter(server.pid, make_url(url).database)
            meter.start()
            empty = meter.stop(_wrk(base + EMPTY_PATH, token, bodies, script, connections=connections, limit=0,
                                    duration_s=seconds))
            _row(f"ceiling (empty endpoint, {workers} uvicorn workers)", empty, client["rate"])
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=30)
    return float(client["rate"])


# ``--server-env KEY=VALUE``: settings every bench server gets on top (a tuning to compare).
_SERVER_SETTINGS: dict[str, str] = {}


def _server_env(url: str, token: str, variant: str) -> dict[str, str]:
    """The bench server's environment: ``url``, ``token`` as the ingest key, no background jobs;
    ``variant`` "off": one transaction per uplink (``BADGETRACK_GROUP_COMMIT_MAX=1``); then
    ``--server-env``'s settings."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("BADGETRACK_", "PROMETHEUS_"))}
    env.update(DATABASE_URL=url, BADGETRACK_INGEST_TOKEN=token, BADGETRACK_LOG_LEVEL="WARNING",
               BADGETRACK_ORIGIN="-27.6008,-48.5187", BADGETRACK_OFFLINE_CHECK_INTERVAL_S="0")
    if variant == "off":  # one transaction per uplink, as before group commit
        env["BADGETRACK_GROUP_COMMIT_MAX"] = "1"
    env.update(_SERVER_SETTINGS)
    return env


def _wait_listening(port: int, process: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("bench/http_responder.py did not start") from None
            time.sleep(0.1)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


_BATCH_METRIC = re.compile(rb"^badgetrack_group_commit_batch_size_(count|sum)(?:\{[^}]*\})? (\S+)$", re.M)


def group_commit_totals(base: str) -> tuple[float, float]:
    """(batches, messages) the server at ``base`` has group-committed so far: the ``_count`` and
    ``_sum`` of its ``badgetrack_group_commit_batch_size`` histogram (every worker's, summed by
    ``/metrics`` in multi-process mode)."""
    import httpx

    response = httpx.get(base + "/metrics", timeout=30)
    response.raise_for_status()
    return parse_group_commit_totals(response.content)


def parse_group_commit_totals(exposition: bytes) -> tuple[float, float]:
    """(batches, messages) from a Prometheus text exposition (:func:`group_commit_totals`)."""
    totals = {b"count": 0.0, b"sum": 0.0}
    for kind, value in _BATCH_METRIC.findall(exposition):
        totals[kind] += float(value)
    return totals[b"count"], totals[b"sum"]


def batch_figures(figures: dict[str, Any], before: tuple[float, float], after: tuple[float, float]) -> None:
    """``batches``, ``batch`` (mean messages per batch) and ``commits_per_uplink`` (batches per
    stored uplink) of one row, from two :func:`group_commit_totals` readings."""
    batches, messages = after[0] - before[0], after[1] - before[1]
    figures["batches"] = batches
    figures["batch"] = messages / batches if batches else float("nan")
    figures["commits_per_uplink"] = batches / figures["stored"] if figures.get("stored") else float("nan")


# --- CPU time from /proc (Linux): the load-robust figure --------------------------------------

_CLOCK_TICKS_S = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _processes() -> dict[int, tuple[int, float, float, str]]:
    """pid -> (ppid, own utime+stime s, reaped children's cutime+cstime s, cmdline) of every
    process we can read (fields 4, 14-17 of proc(5)'s ``stat``; the process line sums its threads)."""
    table: dict[int, tuple[int, float, float, str]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as stat:
                fields = stat.read().rsplit(b")", 1)[1].split()
            with open(f"/proc/{entry.name}/cmdline", "rb") as cmdline:
                command = cmdline.read().replace(b"\0", b" ").decode("utf-8", "replace").strip()
        except OSError:  # gone meanwhile, or not ours to read
            continue
        # fields[0] is field 3 (state): ppid is field 4, utime..cstime fields 14-17.
        own = (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS_S
        reaped = (int(fields[13]) + int(fields[14])) / _CLOCK_TICKS_S
        table[int(entry.name)] = (int(fields[1]), own, reaped, command)
    return table


def process_tree(root_pid: int, table: dict[int, tuple[int, float, float, str]]) -> list[int]:
    """``root_pid`` and all its descendants alive in ``table`` (:func:`_processes`)."""
    children: dict[int, list[int]] = {}
    for pid, (ppid, *_) in table.items():
        children.setdefault(ppid, []).append(pid)
    tree, stack = [], [root_pid]
    while stack:
        pid = stack.pop()
        if pid in table:
            tree.append(pid)
        stack.extend(children.get(pid, ()))
    return tree


def _tree_cpu_s(root_pid: int, table: dict[int, tuple[int, float, float, str]]) -> float:
    """CPU seconds of ``root_pid`` and all its descendants so far, the ones already reaped
    included (their parent's cutime/cstime)."""
    return sum(table[pid][1] + table[pid][2] for pid in process_tree(root_pid, table))


def _postgres_cpu(database: str, table: dict[int, tuple[int, float, float, str]]) -> dict[int, float]:
    """pid -> CPU seconds of the PostgreSQL processes that serve ``database``: its backends (the
    process title names the database: ``postgres: 15/main: user db host(port) state``),
    autovacuum workers on it, and the cluster's own processes (postmaster, checkpointer, WAL
    writer, ...), which work for every database. Other databases' backends are left out (other
    people's tests share the cluster)."""
    found: dict[int, float] = {}
    for pid, (_, own, _, command) in table.items():
        if command.startswith("/") and "postgres" in command.split(" ", 1)[0]:  # the postmaster
            found[pid] = own
        elif command.startswith("postgres: "):
            words = command.split()
            # "postgres: 15/main: walwriter" (cluster) vs "postgres: 15/main: user db ..." (backend)
            is_backend = len(words) >= 5 and ("(" in command or "[local]" in command)
            if (not is_backend and "autovacuum worker" not in command) or database in words:
                found[pid] = own
    return found


def _cpu_delta_s(before: dict[int, float], after: dict[int, float]) -> float:
    """CPU seconds spent between two :func:`_postgres_cpu` readings by the processes alive at the
    second (a process started in between counts in full). A backend that exits in between takes
    its CPU with it (only the postmaster's cutime would have it, mixed with everyone's), so
    totals would go down: the server's pool keeps its connections for the whole run, and the
    bench's own counting connections are opened outside the measured window."""
    return sum(cpu_s - before.get(pid, 0.0) for pid, cpu_s in after.items())


class CpuMeter:
    """CPU seconds of the server tree and of the PostgreSQL processes of one database, between
    :meth:`start` and :meth:`stop`; figures per request."""

    def __init__(self, server_pid: int, database: str | None) -> None:
        self._server_pid = server_pid
        self._database = database
        self._start: tuple[float, dict[int, float]] = (0.0, {})

    def _now(self) -> tuple[float, dict[int, float]]:
        table = _processes()
        return (_tree_cpu_s(self._server_pid, table),
                _postgres_cpu(self._database, table) if self._database else {})

    def start(self) -> None:
        self._start = self._now()

    def stop(self, figures: dict[str, Any]) -> dict[str, Any]:
        """``figures`` plus ``server_ms`` and ``pg_ms``: CPU ms per answered request (see
        :meth:`per`)."""
        server_s, pg = self._now()
        figures["server_s"] = server_s - self._start[0]
        figures["pg_s"] = _cpu_delta_s(self._start[1], pg) if self._database else float("nan")
        return self.per(figures, figures["requests"])

    @staticmethod
    def per(figures: dict[str, Any], count: float) -> dict[str, Any]:
        """``server_ms`` and ``pg_ms`` per ``count``: on ingest rows the uplinks stored in the
        row, as wrk's count leaves out the requests it still had in flight when it stopped."""
        figures["server_ms"] = 1000.0 * figures["server_s"] / max(1.0, count)
        figures["pg_ms"] = 1000.0 * figures["pg_s"] / max(1.0, count)
        return figures


# --- the open-loop client of the paced rows ---------------------------------------------------

PACED_DISPATCH_KEPT = 0.98  # the generator's dispatch rate must reach this fraction of the asked rate
PACED_LOOP_LATE_MS = 10.0  # ... and its loop may wake at most this late (p99) for a scheduled send


def _paced(base: str, token: str, bodies: list[bytes], *, badges: int, rate: float,
           max_connections: int) -> dict[str, Any]:
    """Open loop: ``bodies[i]`` (badge ``i % badges``) is due at ``t0 + i / rate``; see the module
    docstring. Figures as :func:`_wrk`'s plus the generator's own: ``offered`` (the rate it
    dispatched at), ``loop_late_p99_ms``, ``client_ms`` (its CPU per request), ``pool_waits``
    (requests that found every connection busy), ``order_waits`` (requests that waited for
    their badge's previous answer) and ``kept`` (False: the figures are the client's)."""
    import asyncio

    runner: Any = asyncio.run
    try:
        import uvloop

        runner = uvloop.run
    except ImportError:  # plain asyncio: a little more client CPU
        pass
    cpu_before = time.process_time()
    figures: dict[str, Any] = runner(_paced_run(base, token, bodies, badges=badges, rate=rate,
                                                max_connections=max_connections))
    figures["client_ms"] = 1000.0 * (time.process_time() - cpu_before) / max(1, len(bodies))
    return figures


async def _paced_run(base: str, token: str, bodies: list[bytes], *, badges: int, rate: float,
                     max_connections: int) -> dict[str, Any]:
    import asyncio

    from app.cli.load_client import Connection, LoadClientError, Target

    target = Target.parse(base)
    headers = {"Content-Type": "application/json", "Authorization": f"Bearer {token}"}
    idle: asyncio.LifoQueue[Connection] = asyncio.LifoQueue()  # LIFO: as few connections as the load needs
    for _ in range(max_connections):
        idle.put_nowait(Connection(target, headers, timeout_s=30.0))
    latencies_s: list[float] = []
    loop_late_s: list[float] = []
    counts = {"errors": 0, "pool_waits": 0, "order_waits": 0, "in_use": 0, "peak": 0}
    previous: dict[int, asyncio.Task[None]] = {}
    failures: list[tuple[int, str, float]] = []  # (body index, status or error class, seconds from due)

    async def send(index: int, due: float, before: asyncio.Task[None] | None) -> None:
        if before is not None and not before.done():
            counts["order_waits"] += 1
            await asyncio.wait([before])
        if idle.empty():
            counts["pool_waits"] += 1
        connection = await idle.get()
        counts["in_use"] += 1
        counts["peak"] = max(counts["peak"], counts["in_use"])
        try:
            status, _ = await connection.post(INGEST_PATH, bodies[index])
            if status != 200:
                counts["errors"] += 1
                failures.append((index, str(status), time.perf_counter() - due))
        except LoadClientError as error:
            counts["errors"] += 1
            failures.append((index, type(error).__name__, time.perf_counter() - due))
        finally:
            counts["in_use"] -= 1
            idle.put_nowait(connection)
        latencies_s.append(time.perf_counter() - due)

    interval_s = 1.0 / rate
    started = time.perf_counter() + 0.05  # the first send on a schedule, not at once
    for index in range(len(bodies)):
        due = started + index * interval_s
        wait_s = due - time.perf_counter()
        if wait_s > 0:
            await asyncio.sleep(wait_s)
        loop_late_s.append(max(0.0, time.perf_counter() - due))
        badge = index % badges
        previous[badge] = asyncio.create_task(send(index, due, previous.get(badge)))
    dispatched = time.perf_counter()
    await asyncio.gather(*previous.values())
    finished = time.perf_counter()
    while not idle.empty():
        idle.get_nowait().close()
    latencies_s.sort()
    loop_late_s.sort()

    def pct(values: list[float], fraction: float) -> float:
        return 1000.0 * values[min(len(values) - 1, int(fraction * len(values)))] if values else float("nan")

    # dispatch span: from the first due time to the last dispatch, one interval added for the last one
    offered = len(bodies) / (dispatched - started + interval_s)
    loop_late_p99_ms = pct(loop_late_s, 0.99)
    kept = (offered >= PACED_DISPATCH_KEPT * rate and loop_late_p99_ms <= PACED_LOOP_LATE_MS
            and counts["pool_waits"] == 0)
    seconds = finished - started
    return {"requests": len(latencies_s), "seconds": seconds, "rate": len(latencies_s) / seconds,
            "p50_ms": pct(latencies_s, 0.50), "p99_ms": pct(latencies_s, 0.99), "errors": counts["errors"],
            "offered": offered, "loop_late_p99_ms": loop_late_p99_ms, "pool_waits": counts["pool_waits"],
            "order_waits": counts["order_waits"], "peak_connections": counts["peak"], "kept": kept,
            "failures": failures}


def _paced_label(rate: float, figures: dict[str, Any]) -> str:
    """``steady at R/s offered (A/s achieved ...)``, marked when the schedule was not kept."""
    notes = [f"{figures['offered']:.0f}/s achieved", f"loop late p99 {figures['loop_late_p99_ms']:.1f} ms",
             f"client {figures['client_ms']:.2f} ms CPU/req", f"{figures['peak_connections']} conns"]
    if figures["order_waits"]:
        notes.append(f"{figures['order_waits']} waited for their badge")
    if figures["failures"]:
        kinds = Counter(kind for _, kind, _ in figures["failures"])
        notes.append("failed: " + ", ".join(f"{count} {kind}" for kind, count in sorted(kinds.items())))
    label = f"steady at {rate:g}/s offered ({', '.join(notes)})"
    if not figures["kept"]:
        why = []
        if figures["offered"] < PACED_DISPATCH_KEPT * rate or figures["loop_late_p99_ms"] > PACED_LOOP_LATE_MS:
            why.append("generator behind")
        if figures["pool_waits"]:
            why.append(f"{figures['pool_waits']} found all {figures['peak_connections']} connections busy")
        label = f"**SCHEDULE NOT KEPT ({'; '.join(why)})** {label}"
    return label


def _bodies(badges: int, per_badge: int, run_start_s: int) -> tuple[list[bytes], list[bytes]]:
    """(first uplink of every badge, the next ``per_badge`` of every badge interleaved)."""
    # (The paced row takes the last rounds of the second list: ``_split_paced``.)
    from app.cli.simulate import SimulateOptions, fleet_schedule, webhook_body

    options = SimulateOptions(url="http://unused", token="unused", badges=badges, period_s=30.0,
                              duration_s=30.0 * (per_badge + 1))
    schedule = fleet_schedule(options, run_start_s)
    rounds = min(len(uplinks) for uplinks in schedule)
    if rounds < per_badge + 1:
        raise RuntimeError(f"the walks have {rounds} uplinks per badge, {per_badge + 1} needed")
    body = [[webhook_body(options, options.dev_eui(b), schedule[b][n]) for b in range(badges)]
            for n in range(per_badge + 1)]
    return body[0], [item for round_ in body[1:] for item in round_]


def _wrk(url: str, token: str, bodies_file: Path, script: Path, *, connections: int, limit: int,
         duration_s: float) -> dict[str, float]:
    """wrk's figures (closed loop: each connection sends its next request on the answer; the
    paced rows are :func:`_paced`'s, since wrk's ``delay()`` waits after each answer too)."""
    done = script.with_name("done")
    done.unlink(missing_ok=True)
    env = {**os.environ, "BENCH_BODIES": str(bodies_file), "BENCH_TOKEN": token, "BENCH_LIMIT": str(limit),
           "BENCH_CONNECTIONS": str(connections), "BENCH_DONE": str(done)}
    wrk = subprocess.Popen(["wrk", "-t1", f"-c{connections}", f"-d{duration_s:.0f}s", "--timeout", "30s",
                            "-s", str(script), url], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + duration_s + 60
    while wrk.poll() is None and not done.exists() and time.monotonic() < deadline:
        time.sleep(0.005)
    if wrk.poll() is None:
        wrk.send_signal(signal.SIGINT)
    stdout, stderr = wrk.communicate(timeout=60)
    line = next((x for x in stdout.splitlines() if x.startswith("{")), None)
    if wrk.returncode != 0 or line is None:
        raise RuntimeError(f"wrk failed: {stdout}\n{stderr}")
    figures = json.loads(line)
    seconds = figures["duration_us"] / 1e6
    return {"requests": figures["requests"], "seconds": seconds, "rate": figures["requests"] / seconds,
            "p50_ms": figures["p50_us"] / 1000, "p99_ms": figures["p99_us"] / 1000,
            "errors": figures["socket_errors"] + figures["non_2xx"]}


def _paced_rounds(rate: float, badges: int, paced_s: float) -> int:
    """Rounds of every badge's uplinks for a paced row of about ``paced_s`` seconds (at least 2)."""
    return max(2, math.ceil(rate * paced_s / badges))


def _workers_note(workers: int) -> str:
    return "" if workers == 1 else f", {workers} workers"


def run(database_url: str, *, badges: int, per_badge: int, connections: int, ceiling_s: float, repeat: int,
        variants: list[str], paced_rates: list[float], paced_s: float = 6.0, paced_connections: int = 128,
        serve_workers: list[int] | None = None) -> None:
    from sqlalchemy.engine import make_url

    from app.db.migrate import upgrade
    from tests.databases import fresh_postgres_database, stored_uplinks

    serve_workers = serve_workers or [1]
    if shutil.which("wrk") is None:
        raise SystemExit("bench/ingest_ceiling.py needs wrk (Debian: apt-get install wrk)")
    rates = "/".join(f"{rate:g}" for rate in paced_rates)
    print(f"bench/ingest_ceiling.py: {badges} badges, {per_badge} steady uplinks each, wrk -t1 -c{connections}, "
          f"group commit {'/'.join(variants)}, serve --workers {'/'.join(map(str, serve_workers))}, "
          f"paced rows at {rates}/s offered (open loop, {paced_s:g} s, <= {paced_connections} connections), "
          f"{os.cpu_count()} CPUs, load average {_load()} at start; code from {REPO}"
          + "".join(f"; {key}={value}" for key, value in _SERVER_SETTINGS.items()) + "\n")
    print("| row | requests | seconds | per s | p50 ms | p99 ms | errors | vs ceiling "
          "| server ms CPU/uplink | PostgreSQL ms CPU/uplink | batch | commits/uplink |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    client_rate = _client_ceilings(database_url, connections=connections, seconds=ceiling_s,
                                   workers=None if 2 in serve_workers else 2)
    ceilings: dict[int, list[dict[str, float]]] = {workers: [] for workers in serve_workers}
    ingest_rows: list[tuple[str, dict[str, Any]]] = []
    runs = [(workers, attempt, variant) for workers in serve_workers for attempt in range(repeat)
            for variant in variants]
    for workers, attempt, variant in runs:
        with fresh_postgres_database(database_url, prefix="bt_bench_ceiling") as url, \
                tempfile.TemporaryDirectory(prefix="bt-ceiling-") as tmp:
            upgrade(url)
            database = str(make_url(url).database)
            token = secrets.token_urlsafe(16)
            port = _free_port()
            command = ([sys.executable, __file__, "--serve", str(port)] if workers == 1 else
                       [sys.executable, __file__, "--serve-supervised", str(port), "--workers", str(workers)])
            server = subprocess.Popen(command, cwd=REPO, env=_server_env(url, token, variant))
            try:
                script = Path(tmp) / "cycle.lua"
                script.write_text(_LUA)
                rounds = [_paced_rounds(rate, badges, paced_s) for rate in paced_rates]
                first, steady = _bodies(badges, per_badge + sum(rounds), int(time.time()))
                paced: list[list[bytes]] = []
                offset = badges * per_badge
                for count in rounds:
                    paced.append(steady[offset:offset + badges * count])
                    offset += badges * count
                steady = steady[:badges * per_badge]
                files = {}
                for name, items in (("first", first), ("steady", steady)):
                    files[name] = Path(tmp) / f"{name}.jsonl"
                    files[name].write_bytes(b"\n".join(items) + b"\n")
                base = f"http://127.0.0.1:{port}"
                _wait_ready(base, token, server)
                if workers > 1:
                    time.sleep(2.0)  # every worker up, not just the first
                # Warm-up: numba's filter kernel, the prepared statements of a few connections (every worker).
                warm, _ = _bodies(connections * workers, 0, int(time.time()))
                files["warm"] = Path(tmp) / "warm.jsonl"
                files["warm"].write_bytes(b"\n".join(warm) + b"\n")
                _wrk(base + INGEST_PATH, token, files["warm"], script, connections=connections,
                     limit=len(warm), duration_s=60)
                _wrk(base + EMPTY_PATH, token, files["steady"], script, connections=connections, limit=0,
                     duration_s=2)

                def ceiling(base: str = base, token: str = token, bodies: Path = files["steady"],
                            script: Path = script, workers: int = workers, database: str = database,
                            server_pid: int = server.pid) -> None:
                    meter = CpuMeter(server_pid, database)
                    meter.start()
                    figures = meter.stop(_wrk(base + EMPTY_PATH, token, bodies, script, connections=connections,
                                              limit=0, duration_s=ceiling_s))
                    ceilings[workers].append(figures)
                    kind = "empty endpoint" if workers == 1 else f"empty endpoint, {workers} uvicorn workers"
                    _row(f"ceiling ({kind}) #{len(ceilings[workers])}", figures, None)

                ceiling()
                for name, label in (("first", "first-seen badges"), ("steady", "steady state")):
                    before = stored_uplinks(url)
                    items = first if name == "first" else steady
                    batches_before = group_commit_totals(base)
                    meter = CpuMeter(server.pid, database)
                    meter.start()
                    figures = meter.stop(_wrk(base + INGEST_PATH, token, files[name], script,
                                              connections=connections, limit=len(items), duration_s=600))
                    batches_after = group_commit_totals(base)
                    figures["stored"] = stored = stored_uplinks(url) - before
                    CpuMeter.per(figures, stored)
                    batch_figures(figures, batches_before, batches_after)
                    label = f"{label}, group commit {variant}{_workers_note(workers)}"
                    ingest_rows.append((label, figures))
                    _row(f"TTS webhook, {label} (run {attempt + 1}; {stored} stored)", figures,
                         ceilings[workers][-1]["rate"])
                    ceiling()
                for rate, items in zip(paced_rates, paced, strict=True):
                    before = stored_uplinks(url)
                    batches_before = group_commit_totals(base)
                    meter = CpuMeter(server.pid, database)
                    meter.start()
                    figures = meter.stop(_paced(base, token, items, badges=badges, rate=rate,
                                                max_connections=paced_connections))
                    batches_after = group_commit_totals(base)
                    figures["stored"] = stored = stored_uplinks(url) - before
                    batch_figures(figures, batches_before, batches_after)
                    key = f"steady at {rate:g}/s offered, group commit {variant}{_workers_note(workers)}"
                    ingest_rows.append((key, figures))
                    label = f"{_paced_label(rate, figures)}, group commit {variant}{_workers_note(workers)}"
                    _row(f"TTS webhook, {label} (run {attempt + 1}; {stored} stored)", figures, None)
            finally:
                server.send_signal(signal.SIGTERM)
                server.wait(timeout=30)
    _summary(ingest_rows, ceilings, client_rate, variants=variants, paced_rates=paced_rates,
             serve_workers=serve_workers)


def _summary(ingest_rows: list[tuple[str, dict[str, Any]]], ceilings: dict[int, list[dict[str, float]]],
             client_rate: float, *, variants: list[str], paced_rates: list[float], serve_workers: list[int]) -> None:
    """The medians under the table: per worker count its ceiling, every variant's rows as a
    fraction of it, the paced rows, and the CPU bound."""
    def rows(key: str) -> list[dict[str, Any]]:
        return [figures for name, figures in ingest_rows if name == key]

    bounds: list[str] = []
    cores = os.cpu_count() or 1
    for workers in serve_workers:
        rates = [f["rate"] for f in ceilings[workers]]
        ceiling_rate = statistics.median(rates)
        note = _workers_note(workers)
        print(f"\nceiling{note}: median {ceiling_rate:.0f} requests/s over {len(rates)} rows "
              f"(min {min(rates):.0f}, max {max(rates):.0f}), "
              f"{statistics.median(f['server_ms'] for f in ceilings[workers]):.3f} ms server CPU/request")
        for variant in variants:
            for label in ("first-seen badges", "steady state"):
                found = rows(f"{label}, group commit {variant}{note}")
                rate = statistics.median(f["rate"] for f in found)
                server_ms = statistics.median(f["server_ms"] for f in found)
                pg_ms = statistics.median(f["pg_ms"] for f in found)
                print(f"group commit {variant}{note}, {label}: median {rate:.0f} uplinks/s = "
                      f"{100 * rate / ceiling_rate:.1f} % of the ceiling; CPU/uplink server {server_ms:.2f} ms + "
                      f"PostgreSQL {pg_ms:.2f} ms; {_batches_note(found)}")
                bounds.append(f"group commit {variant}{note}, {label}: {cores} cores / ({server_ms:.2f} + "
                              f"{pg_ms:.2f}) ms = {1000.0 * cores / (server_ms + pg_ms):.0f} uplinks/s")
            for paced_rate in paced_rates:
                found = rows(f"steady at {paced_rate:g}/s offered, group commit {variant}{note}")
                worst = max(found, key=lambda f: f["p99_ms"])
                kept = "" if all(f["kept"] for f in found) else " (SCHEDULE NOT KEPT in a run: see the rows)"
                print(f"group commit {variant}{note}, paced at {paced_rate:g}/s offered "
                      f"({min(f['offered'] for f in found):.0f}/s achieved): "
                      f"{statistics.median(f['rate'] for f in found):.0f} uplinks/s answered, "
                      f"p99 {worst['p99_ms']:.1f} ms from the scheduled send (worst run), "
                      f"{sum(f['errors'] for f in found)} errors; {_batches_note(found)}{kept}")
                server_ms = statistics.median(f["server_ms"] for f in found)
                pg_ms = statistics.median(f["pg_ms"] for f in found)
                bounds.append(f"group commit {variant}{note}, paced at {paced_rate:g}/s: {cores} cores / "
                              f"({server_ms:.2f} + {pg_ms:.2f}) ms = {1000.0 * cores / (server_ms + pg_ms):.0f} "
                              f"uplinks/s")
    print(f"client ceiling: {client_rate:.0f} requests/s (wrk alone); the one-worker ceiling is "
          f"{100 * statistics.median(f['rate'] for f in ceilings[serve_workers[0]]) / client_rate:.0f} % of it"
          if serve_workers[0] == 1 else f"client ceiling: {client_rate:.0f} requests/s (wrk alone)")
    print("CPU bound (rate <= cores / (server + PostgreSQL CPU per uplink), whatever the machine's other load):")
    for bound in bounds:
        print(f"  {bound}")
    print(f"load average at the end: {_load()}")


def _batches_note(found: list[dict[str, Any]]) -> str:
    """The rows' median group-commit batch and commits per uplink."""
    return (f"batch {statistics.median(f['batch'] for f in found):.1f} messages, "
            f"{statistics.median(f['commits_per_uplink'] for f in found):.3f} commits/uplink")


def _load() -> str:
    """``uptime``'s three load averages (1, 5, 15 min)."""
    return "/".join(f"{value:.1f}" for value in os.getloadavg())


def _row(label: str, figures: dict[str, float], ceiling_rate: float | None) -> None:
    ratio = f"{100 * figures['rate'] / ceiling_rate:.1f} %" if ceiling_rate else ""
    pg_ms = figures.get("pg_ms", float("nan"))
    batch, commits = figures.get("batch"), figures.get("commits_per_uplink")
    batches = "" if batch is None else f" {batch:.1f} | {commits:.3f} |"
    print(f"| {label} | {figures['requests']:.0f} | {figures['seconds']:.2f} | {figures['rate']:.0f} | "
          f"{figures['p50_ms']:.1f} | {figures['p99_ms']:.1f} | {figures['errors']:.0f} | {ratio} | "
          f"{figures.get('server_ms', float('nan')):.3f} | {'' if math.isnan(pg_ms) else f'{pg_ms:.3f}'} |"
          + (batches or " | |"), flush=True)


def _wait_ready(base: str, token: str, server: subprocess.Popen[bytes]) -> None:
    import httpx

    deadline = time.monotonic() + 90
    while True:
        try:
            httpx.post(base + EMPTY_PATH, headers={"Authorization": f"Bearer {token}"}, timeout=10).raise_for_status()
            return
        except httpx.TransportError:
            if server.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("bench server did not start") from None
            time.sleep(0.2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--serve", type=int, help=argparse.SUPPRESS)  # the child process (one worker)
    parser.add_argument("--serve-supervised", type=int, help=argparse.SUPPRESS)  # the child of --workers N
    parser.add_argument("--workers", type=int, default=2, help=argparse.SUPPRESS)
    parser.add_argument("--database-url", default=os.environ.get("BENCH_DATABASE_URL"))
    parser.add_argument("--badges", type=int, default=1000)
    parser.add_argument("--uplinks-per-badge", type=int, default=4)
    parser.add_argument("--connections", type=int, default=16)
    parser.add_argument("--ceiling-s", type=float, default=5.0)
    parser.add_argument("--repeat", type=int, default=1, help="runs, each on a fresh database")
    parser.add_argument("--group-commit", default="on",
                        help="comma-separated off,on: a server per variant in each run "
                             "(off: BADGETRACK_GROUP_COMMIT_MAX=1, one transaction per uplink)")
    parser.add_argument("--paced-rate", default="333",
                        help="comma-separated uplinks/s the open-loop steady-state rows offer, e.g. 333,500 "
                             "(the p99 at 333 is issue 11's latency goal)")
    parser.add_argument("--paced-s", type=float, default=6.0, help="about how long each paced row runs")
    parser.add_argument("--paced-connections", type=int, default=128,
                        help="keep-alive connections the open-loop client may open at most")
    parser.add_argument("--serve-workers", default="1",
                        help="comma-separated `serve --workers` counts, e.g. 1,2: every run once per count, "
                             "against the ceiling of the same count")
    parser.add_argument("--server-env", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting for every bench server, e.g. BADGETRACK_GROUP_COMMIT_MS=10 (repeatable)")
    args = parser.parse_args()
    for setting in args.server_env:
        key, sep, value = setting.partition("=")
        if not sep or not key.startswith("BADGETRACK_"):
            raise SystemExit(f"--server-env {setting!r}: expected BADGETRACK_NAME=VALUE")
        _SERVER_SETTINGS[key] = value
    if args.serve:
        _serve(args.serve)
        return
    if args.serve_supervised:
        _serve_workers(args.serve_supervised, args.workers)
        return
    if not args.database_url:
        raise SystemExit("--database-url (PostgreSQL admin URL) is required")
    run(args.database_url, badges=args.badges, per_badge=args.uplinks_per_badge, connections=args.connections,
        ceiling_s=args.ceiling_s, repeat=args.repeat, variants=args.group_commit.split(","),
        paced_rates=[float(rate) for rate in args.paced_rate.split(",")], paced_s=args.paced_s,
        paced_connections=args.paced_connections,
        serve_workers=[int(count) for count in args.serve_workers.split(",")])


if __name__ == "__main__":
    main()
