"""bench/ingest_ceiling.py's own instruments: the open-loop client of the paced rows and the CPU
meters from /proc. A benchmark whose client hides queueing (coordinated omission) or whose CPU
column misses a worker would print wrong figures without failing, so they are tested here,
against a real HTTP server on loopback, real processes and the real PostgreSQL."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from bench.ingest_ceiling import (
    _cpu_delta_s,
    _paced,
    _postgres_cpu,
    _processes,
    _tree_cpu_s,
    batch_figures,
    parse_group_commit_totals,
)
from tests.databases import fresh_postgres_database


@contextmanager
def _slow_server(delay_s: float) -> Iterator[tuple[str, dict[str, Any]]]:
    """An HTTP/1.1 keep-alive server on loopback answering every POST ``200 {}`` after
    ``delay_s``; it records every body's ``badge``/``n`` as it arrives and whether a badge ever
    had two requests in flight."""
    seen: dict[str, Any] = {"arrivals": [], "overlap": False}
    in_flight: set[int] = set()
    ready = threading.Event()
    holder: dict[str, Any] = {}

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                              if line.lower().startswith(b"content-length:"))
                body = json.loads(await reader.readexactly(length))
                if body["badge"] in in_flight:
                    seen["overlap"] = True
                in_flight.add(body["badge"])
                seen["arrivals"].append((body["badge"], body["n"]))
                await asyncio.sleep(delay_s)
                in_flight.discard(body["badge"])
                writer.write(b"HTTP/1.1 200 OK\r\nContent-Length: 2\r\n\r\n{}")
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            writer.close()

    async def serve() -> None:
        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        holder["port"] = server.sockets[0].getsockname()[1]
        holder["stop"] = asyncio.Event()
        holder["loop"] = asyncio.get_running_loop()
        ready.set()
        await holder["stop"].wait()
        server.close()

    thread = threading.Thread(target=asyncio.run, args=(serve(),), daemon=True)
    thread.start()
    assert ready.wait(10)
    try:
        yield f"http://127.0.0.1:{holder['port']}", seen
    finally:
        holder["loop"].call_soon_threadsafe(holder["stop"].set)
        thread.join(10)


def _bodies(count: int, badges: int) -> list[bytes]:
    return [json.dumps({"badge": i % badges, "n": i}).encode() for i in range(count)]


def test_paced_client_keeps_its_schedule_against_a_fast_server() -> None:
    with _slow_server(0.002) as (base, seen):
        figures = _paced(base, "token", _bodies(200, 50), badges=50, rate=200.0, max_connections=32)
    assert figures["requests"] == 200 and figures["errors"] == 0
    assert 0.95 * 200.0 <= figures["offered"] <= 1.05 * 200.0  # the schedule's rate, not the server's
    assert 0.9 <= figures["seconds"] <= 2.0  # 200 requests at 200/s: about one second, not at once
    assert figures["pool_waits"] == 0
    assert not seen["overlap"]


def test_paced_client_counts_queueing_from_the_scheduled_send() -> None:
    """2 connections to a server taking 50 ms: capacity 40/s against 100/s offered. A closed-loop
    client would report ~50 ms; counted from the schedule the queue shows (the 100th request is
    due at 1 s and answered at ~2.5 s), and the row is marked as not kept."""
    badges = 3
    with _slow_server(0.05) as (base, seen):
        figures = _paced(base, "token", _bodies(100, badges), badges=badges, rate=100.0, max_connections=2)
    assert figures["requests"] == 100 and figures["errors"] == 0
    assert figures["p99_ms"] > 1000.0 and figures["p50_ms"] > 300.0
    assert figures["pool_waits"] > 0 and not figures["kept"]
    assert not seen["overlap"]  # never two uplinks of one badge in flight
    for badge in range(badges):  # and each badge's in order
        numbers = [n for b, n in seen["arrivals"] if b == badge]
        assert numbers == sorted(numbers) and len(numbers) == len(range(badge, 100, badges))


_BURN = "import time\nwhile time.process_time() < 0.3: pass\n"


def test_tree_cpu_counts_live_and_reaped_descendants() -> None:
    """A parent that ran one child to its end (reaped: in the parent's cutime) and keeps a second
    one alive after it burnt its CPU: the tree holds both children's 0.3 s."""
    script = (f"import subprocess, sys, time\n"
              f"subprocess.run([sys.executable, '-c', {_BURN!r}], check=True)\n"
              f"alive = subprocess.Popen([sys.executable, '-c', {_BURN + 'time.sleep(60)'!r}])\n"
              f"time.sleep(1.5)\nprint('ready', flush=True)\nalive.wait()\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None and parent.stdout.readline().strip() == "ready"
        table = _processes()
        assert _tree_cpu_s(parent.pid, table) >= 0.58
        assert _tree_cpu_s(os.getpid(), table) >= _tree_cpu_s(parent.pid, table)  # ours includes it
    finally:
        for pid, (ppid, *_) in _processes().items():
            if ppid == parent.pid:
                os.kill(pid, 9)
        parent.wait(10)


def test_postgres_cpu_counts_the_backends_of_its_database_only() -> None:
    admin_url = os.environ.get("TEST_DATABASE_URL")
    if not admin_url:
        pytest.skip("TEST_DATABASE_URL not set")
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    with fresh_postgres_database(admin_url, prefix="bt_test_ceiling") as url:
        name = str(make_url(url).database)
        engine = create_engine(url)
        try:
            with engine.connect() as connection:
                connection.execute(text("SELECT 1"))
                before = _processes()
                started = time.monotonic()
                connection.execute(text("SELECT count(*) FROM generate_series(1, 20000000)"))
                wall_s = time.monotonic() - started
                after = _processes()
        finally:
            engine.dispose()
    ours = _cpu_delta_s(_postgres_cpu(name, before), _postgres_cpu(name, after))
    others = _cpu_delta_s(_postgres_cpu("no_such_database", before), _postgres_cpu("no_such_database", after))
    assert ours - others >= 0.5 * wall_s > 0.05  # the query's backend, at least half its wall time on CPU



@pytest.mark.parametrize("setting", ["BADGETRACK_GROUP_COMMIT_MS", "DATABASE_URL=sqlite://", "=5"])
def test_a_malformed_server_env_stops_the_bench_before_it_runs(setting: str) -> None:
    done = subprocess.run([sys.executable, "bench/ingest_ceiling.py", "--database-url", "postgresql+psycopg://unused/x",
                           "--server-env", setting], capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "expected BADGETRACK_NAME=VALUE" in done.stderr, done.stderr


def test_server_env_settings_go_to_every_bench_server(monkeypatch: pytest.MonkeyPatch) -> None:
    from bench import ingest_ceiling

    monkeypatch.setitem(ingest_ceiling._SERVER_SETTINGS, "BADGETRACK_GROUP_COMMIT_MS", "10")
    env = ingest_ceiling._server_env("postgresql+psycopg://h/db", "token", "off")
    assert env["BADGETRACK_GROUP_COMMIT_MS"] == "10" and env["BADGETRACK_GROUP_COMMIT_MAX"] == "1"
    assert env["DATABASE_URL"] == "postgresql+psycopg://h/db" and env["BADGETRACK_INGEST_TOKEN"] == "token"


def test_batch_columns_read_the_servers_group_commit_histogram() -> None:
    """The batch and commits/uplink columns: deltas of the histogram's _count and _sum as
    ``/metrics`` renders them (the process's real registry), per stored uplink."""
    from app.common import metrics

    before = parse_group_commit_totals(metrics.render())
    for size in (3, 5, 12):
        metrics.record_group_commit(size)
    after = parse_group_commit_totals(metrics.render())
    assert (after[0] - before[0], after[1] - before[1]) == (3.0, 20.0)
    figures: dict[str, Any] = {"stored": 20}
    batch_figures(figures, before, after)
    assert figures["batches"] == 3.0
    assert figures["batch"] == pytest.approx(20 / 3)
    assert figures["commits_per_uplink"] == pytest.approx(3 / 20)
