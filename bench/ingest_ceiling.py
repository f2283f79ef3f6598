"""Ingest against the HTTP ceiling: the TTS webhook vs. an empty authenticated JSON endpoint on the
same uvicorn, driven by the same efficient client (wrk, C, with a Lua script cycling through
pre-built webhook bodies), in one run.

The server is ``create_app`` (what ``badgetrack serve`` runs) in a subprocess on PostgreSQL, with
one route added: ``POST /bench/empty``, which authenticates the ingest key exactly as the
webhook does (same dependency, same key cache, same middleware) and answers ``{}``. Its rate is
what this uvicorn, this client and this machine can do at all; ingest is reported as a fraction
of it. Ceiling and ingest rows alternate (ceiling, first-seen, ceiling, steady, ceiling ...), so
that a shared machine's load drifting over the run hits both alike.

Rows:
- ``first-seen``: the first uplink of each of ``--badges`` new badges (badge row created);
- ``steady``: the next ``--uplinks-per-badge`` uplinks of those badges, interleaved (every
  badge's n-th uplink, then every badge's (n+1)-th), so a badge's uplinks are ``--badges``
  requests apart and never in flight together with ``--connections`` below that.
Bodies come from ``badgetrack simulate``'s fleet (``app.cli.simulate.fleet_schedule``).

Usage::

    .venv/bin/python bench/ingest_ceiling.py --database-url postgresql+psycopg://postgres@127.0.0.1/test \
        [--badges 1000] [--uplinks-per-badge 4] [--connections 16] [--ceiling-s 5] [--repeat 2]

(also ``bench/ingest.py --modes ceiling``). Needs ``wrk`` (Debian: ``apt-get install wrk``).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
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
local pace_ms = tonumber(os.getenv("BENCH_PACE_MS") or "0")
if pace_ms > 0 then delay = function() return pace_ms end end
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
    """``app`` plus ``POST /bench/empty``: the ingest key's authentication, then ``{}``."""
    from fastapi import Depends

    from app.access.auth import require_role

    async def empty() -> dict[str, Any]:
        return {}

    app.add_api_route(EMPTY_PATH, empty, methods=["POST"],
                      dependencies=[Depends(require_role("ingest", operator=False))])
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
    """The child: the empty endpoint on ``workers`` workers, as ``serve --workers N`` runs them."""
    import uvicorn

    from app.cli.metrics import multiprocess_directory
    from app.cli.supervisor import Supervisor

    sock = uvicorn.Config("bench", host="127.0.0.1", port=port, log_config=None).bind_socket()
    with multiprocess_directory():
        Supervisor(sock, _worker_with_empty, workers=workers, stop_timeout_s=30.0).run()


def _client_ceilings(database_url: str, *, connections: int, seconds: float, workers: int) -> float:
    """What the client can do here, printed as rows: wrk, with the same script, bodies and
    connections as every other row, against (1) bench/http_responder.py, a responder that only
    answers ``{}`` (the client's own ceiling: nothing on the server side to wait for), and (2) the
    empty endpoint on ``workers`` uvicorn workers (the server ceiling with both cores serving).
    Returns (1)'s rate."""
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
            client = _wrk(f"http://127.0.0.1:{port}/", token, bodies, script, connections=connections, limit=0,
                          duration_s=seconds)
            _row("client ceiling (wrk vs bench/http_responder.py)", client, None)
        finally:
            responder.send_signal(signal.SIGTERM)
            responder.wait(timeout=30)
        upgrade(url)
        env = {k: v for k, v in os.environ.items() if not k.startswith(("BADGETRACK_", "PROMETHEUS_"))}
        env.update(DATABASE_URL=url, BADGETRACK_INGEST_TOKEN=token, BADGETRACK_LOG_LEVEL="WARNING",
                   BADGETRACK_ORIGIN="-27.6008,-48.5187", BADGETRACK_OFFLINE_CHECK_INTERVAL_S="0")
        port = _free_port()
        server = subprocess.Popen([sys.executable, __file__, "--serve-workers", str(port), "--workers",
                                   str(workers)], cwd=REPO, env=env)
        try:
            base = f"http://127.0.0.1:{port}"
            _wait_ready(base, token, server)
            time.sleep(2.0)  # every worker up, not just the first
            _wrk(base + EMPTY_PATH, token, bodies, script, connections=connections, limit=0, duration_s=2)
            empty = _wrk(base + EMPTY_PATH, token, bodies, script, connections=connections, limit=0,
                         duration_s=seconds)
            _row(f"ceiling (empty endpoint, {workers} uvicorn workers)", empty, client["rate"])
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=30)
    return client["rate"]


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
         duration_s: float, pace_ms: float = 0.0) -> dict[str, float]:
    """wrk's figures; ``pace_ms`` > 0: each connection waits that long before each request (wrk's
    ``delay()``), offering about ``connections / pace`` requests/s instead of as many as it can."""
    done = script.with_name("done")
    done.unlink(missing_ok=True)
    env = {**os.environ, "BENCH_BODIES": str(bodies_file), "BENCH_TOKEN": token, "BENCH_LIMIT": str(limit),
           "BENCH_CONNECTIONS": str(connections), "BENCH_DONE": str(done), "BENCH_PACE_MS": f"{pace_ms:.3f}"}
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


PACED_ROUNDS = 2  # rounds of every badge's uplinks kept for the paced row


def run(database_url: str, *, badges: int, per_badge: int, connections: int, ceiling_s: float, repeat: int,
        variants: list[str], paced_rate: float) -> None:
    from app.db.migrate import upgrade
    from tests.databases import fresh_postgres_database, stored_uplinks

    if shutil.which("wrk") is None:
        raise SystemExit("bench/ingest_ceiling.py needs wrk (Debian: apt-get install wrk)")
    print(f"bench/ingest_ceiling.py: {badges} badges, {per_badge} steady uplinks each, wrk -t1 -c{connections}, "
          f"group commit {'/'.join(variants)}, paced row at {paced_rate:g}/s offered, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} at start; code from {REPO}\n")
    print("| row | requests | seconds | per s | p50 ms | p99 ms | errors | vs ceiling |")
    print("|---|---|---|---|---|---|---|---|")
    client_rate = _client_ceilings(database_url, connections=connections, seconds=ceiling_s, workers=2)
    ceilings: list[float] = []
    ingest_rows: list[tuple[str, dict[str, float]]] = []
    for attempt, variant in ((attempt, variant) for attempt in range(repeat) for variant in variants):
        with fresh_postgres_database(database_url, prefix="bt_bench_ceiling") as url, \
                tempfile.TemporaryDirectory(prefix="bt-ceiling-") as tmp:
            upgrade(url)
            token = secrets.token_urlsafe(16)
            port = _free_port()
            env = {k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_")}
            env.update(DATABASE_URL=url, BADGETRACK_INGEST_TOKEN=token, BADGETRACK_LOG_LEVEL="WARNING",
                       BADGETRACK_ORIGIN="-27.6008,-48.5187", BADGETRACK_OFFLINE_CHECK_INTERVAL_S="0")
            if variant == "off":  # one transaction per uplink, as before group commit
                env["BADGETRACK_GROUP_COMMIT_MAX"] = "1"
            server = subprocess.Popen([sys.executable, __file__, "--serve", str(port)], cwd=REPO, env=env)
            try:
                script = Path(tmp) / "cycle.lua"
                script.write_text(_LUA)
                first, steady = _bodies(badges, per_badge + PACED_ROUNDS, int(time.time()))
                steady, paced = steady[:badges * per_badge], steady[badges * per_badge:]
                files = {}
                for name, items in (("first", first), ("steady", steady), ("paced", paced)):
                    files[name] = Path(tmp) / f"{name}.jsonl"
                    files[name].write_bytes(b"\n".join(items) + b"\n")
                base = f"http://127.0.0.1:{port}"
                _wait_ready(base, token, server)
                # Warm-up: numba's filter kernel, the prepared statements of a few connections.
                warm, _ = _bodies(connections, 0, int(time.time()))
                files["warm"] = Path(tmp) / "warm.jsonl"
                files["warm"].write_bytes(b"\n".join(warm) + b"\n")
                _wrk(base + INGEST_PATH, token, files["warm"], script, connections=connections,
                     limit=len(warm), duration_s=60)
                _wrk(base + EMPTY_PATH, token, files["steady"], script, connections=connections, limit=0,
                     duration_s=2)

                def ceiling(base: str = base, token: str = token, bodies: Path = files["steady"],
                            script: Path = script) -> None:
                    figures = _wrk(base + EMPTY_PATH, token, bodies, script, connections=connections,
                                   limit=0, duration_s=ceiling_s)
                    ceilings.append(figures["rate"])
                    _row(f"ceiling (empty endpoint) #{len(ceilings)}", figures, None)

                ceiling()
                rows = (("first", "first-seen badges"), ("steady", "steady state"),
                        ("paced", f"steady at {paced_rate:g}/s offered"))
                for name, label in rows:
                    before = stored_uplinks(url)
                    items = {"first": first, "steady": steady, "paced": paced}[name]
                    pace_ms = 1000.0 * connections / paced_rate if name == "paced" else 0.0
                    figures = _wrk(base + INGEST_PATH, token, files[name], script, connections=connections,
                                   limit=len(items), duration_s=600, pace_ms=pace_ms)
                    stored = stored_uplinks(url) - before
                    figures["stored"] = stored
                    label = f"{label}, group commit {variant}"
                    ingest_rows.append((label, figures))
                    _row(f"TTS webhook, {label} (run {attempt + 1}; {stored} stored)", figures,
                         None if name == "paced" else ceilings[-1])
                    if name != "paced":
                        ceiling()
            finally:
                server.send_signal(signal.SIGTERM)
                server.wait(timeout=30)
    ceiling_rate = statistics.median(ceilings)
    print(f"\nceiling: median {ceiling_rate:.0f} requests/s over {len(ceilings)} rows "
          f"(min {min(ceilings):.0f}, max {max(ceilings):.0f})")
    for variant in variants:
        for label in ("first-seen badges", "steady state"):
            rates = [f["rate"] for name, f in ingest_rows if name == f"{label}, group commit {variant}"]
            print(f"group commit {variant}, {label}: median {statistics.median(rates):.0f} uplinks/s = "
                  f"{100 * statistics.median(rates) / ceiling_rate:.1f} % of the ceiling")
        paced_label = f"steady at {paced_rate:g}/s offered, group commit {variant}"
        paced_rows = [f for name, f in ingest_rows if name == paced_label]
        print(f"group commit {variant}, paced: {statistics.median(f['rate'] for f in paced_rows):.0f} uplinks/s "
              f"answered, p99 {max(f['p99_ms'] for f in paced_rows):.1f} ms (worst run)")
    print(f"client ceiling: {client_rate:.0f} requests/s (wrk alone); the one-worker ceiling is "
          f"{100 * ceiling_rate / client_rate:.0f} % of it")
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")


def _row(label: str, figures: dict[str, float], ceiling_rate: float | None) -> None:
    ratio = f"{100 * figures['rate'] / ceiling_rate:.1f} %" if ceiling_rate else ""
    print(f"| {label} | {figures['requests']:.0f} | {figures['seconds']:.2f} | {figures['rate']:.0f} | "
          f"{figures['p50_ms']:.1f} | {figures['p99_ms']:.1f} | {figures['errors']:.0f} | {ratio} |", flush=True)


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
    parser.add_argument("--serve", type=int, help=argparse.SUPPRESS)  # the child process
    parser.add_argument("--serve-workers", type=int, help=argparse.SUPPRESS)  # the child of the 2-worker row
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
    parser.add_argument("--paced-rate", type=float, default=333.0,
                        help="requests/s the paced steady-state row offers (its p99 is the latency goal)")
    args = parser.parse_args()
    if args.serve:
        _serve(args.serve)
        return
    if args.serve_workers:
        _serve_workers(args.serve_workers, args.workers)
        return
    if not args.database_url:
        raise SystemExit("--database-url (PostgreSQL admin URL) is required")
    run(args.database_url, badges=args.badges, per_badge=args.uplinks_per_badge, connections=args.connections,
        ceiling_s=args.ceiling_s, repeat=args.repeat, variants=args.group_commit.split(","),
        paced_rate=args.paced_rate)


if __name__ == "__main__":
    main()
