"""``badgetrack simulate`` against a real server on loopback: every uplink it reports as
delivered is stored, in order per badge, on both databases and in both webhook formats; and the
fleet's schedule (``fleet_schedule``) has no burst of its own making after the start-up."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from sqlalchemy import select

from app.cli.simulate import SimulateOptions, fleet_schedule
from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge, Uplink
from tests.e2e.conftest import serve

REPO = Path(__file__).resolve().parents[2]


def _simulate(*args: str, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_")}
    return subprocess.run([sys.executable, "-m", "app.cli", "simulate", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout_s)


def _stored(database_url: str, prefix: str) -> dict[str, list[tuple[int, str]]]:
    """(f_cnt, status) of every stored uplink per DevEUI starting with ``prefix``, in storage order
    (The Things Stack leaves out an f_cnt of 0)."""
    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            rows = session.execute(
                select(Badge.dev_eui, Uplink.f_cnt, Uplink.status)
                .join(Badge, Badge.id == Uplink.badge_id)
                .where(Badge.dev_eui.startswith(prefix))
                .order_by(Uplink.id)
            ).all()
    finally:
        engine.dispose()
    stored: dict[str, list[tuple[int, str]]] = {}
    for dev_eui, f_cnt, status in rows:
        stored.setdefault(dev_eui, []).append((f_cnt or 0, status))
    return stored


@pytest.mark.parametrize("network", ["tts", "chirpstack"])
def test_every_uplink_simulate_delivered_is_stored_in_order(database_url: str, network: str) -> None:
    with serve(database_url) as server:
        run = _simulate("--url", server.base_url, "--token", server.ingest_token, "--badges", "12",
                        "--period-s", "1", "--duration-s", "4", "--network", network, "--connections", "4",
                        "--walks", "3", "--json")
        assert run.returncode == 0, run.stderr + run.stdout
        summary = json.loads(run.stdout)
        stored = _stored(database_url, summary["dev_eui_prefix"])
    assert summary["failed"] == 0 and summary["sent"] == summary["scheduled"] >= 12 * 3
    assert summary["acknowledged"] == summary["sent"] == sum(len(rows) for rows in stored.values())
    assert summary["statuses"] == {"processed": summary["acknowledged"]}
    assert len(stored) == 12
    for rows in stored.values():  # one request in flight per badge: stored in sending order
        assert rows == [(f_cnt, "processed") for f_cnt in range(len(rows))]
    assert "sent" in run.stderr and "p99" in run.stderr  # the progress display


def test_a_rate_cap_holds_and_refusals_are_counted_as_failed(database_url: str) -> None:
    with serve(database_url) as server:
        run = _simulate("--url", server.base_url, "--token", "not-a-key", "--badges", "20", "--period-s", "1",
                        "--duration-s", "2", "--rate", "10", "--walks", "2", "--json", "--quiet")
        summary = json.loads(run.stdout)
        stored = _stored(database_url, summary["dev_eui_prefix"])
    assert run.returncode == 1 and run.stderr == ""
    assert summary["acknowledged"] == 0 and summary["failed"] == summary["sent"] == summary["scheduled"] >= 40
    assert summary["failures"] == {"401": summary["sent"]} and stored == {}
    assert summary["rate"] <= 10.5  # 40 sends at <= 10/s take >= 3.9 s


def test_a_signal_stops_the_run_with_its_summary(database_url: str) -> None:
    with serve(database_url) as server:
        env = {k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_")}
        process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "simulate", "--url", server.base_url, "--token", server.ingest_token,
             "--badges", "4", "--period-s", "1", "--duration-s", "600", "--walks", "2", "--json", "--quiet"],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while not _stored(database_url, "") and time.monotonic() < deadline:  # it is sending
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=60)
        summary = json.loads(stdout)
        stored = _stored(database_url, summary["dev_eui_prefix"])
    assert process.returncode == 1 and stderr == "", stderr
    assert summary["stopped"] and 0 < summary["sent"] < summary["scheduled"] and summary["failed"] == 0
    assert summary["acknowledged"] == summary["sent"] == sum(len(rows) for rows in stored.values())


def test_the_fleets_fix_uplinks_are_spread_over_the_fix_period_not_aligned() -> None:
    """After the start-up (every badge's first fixes, its first 3 periods), a badge takes a fix
    every 8 periods. Were every badge's fix phase the same, the whole fleet's fix uplinks (each
    an uplink of its own, on top of the periodic ones) would fall in one period of every eight: a
    burst of about twice the mean rate every 240 s at 30 s. Spread per badge, every period after
    the start-up carries about an eighth of the fleet's fixes, and the total rate is flat."""
    badges, period_s = 400, 30.0
    options = SimulateOptions(url="http://unused", token="unused", badges=badges, period_s=period_s,
                              duration_s=600.0, walks=8)
    schedule = fleet_schedule(options, int(time.time()))
    fixes: Counter[int] = Counter()
    totals: Counter[int] = Counter()
    for uplinks in schedule:
        assert [u.f_cnt for u in uplinks] == list(range(len(uplinks)))  # per-badge order kept
        assert all(a.due_s <= b.due_s for a, b in zip(uplinks, uplinks[1:], strict=False))
        for uplink in uplinks:
            totals[int(uplink.due_s // period_s)] += 1
            # A GNSS attempt's uplink: its fix, or the flag of a failed attempt (no fix).
            fixes[int(uplink.due_s // period_s)] += uplink.template.fix is not None or uplink.template.fix_failed
    steady = range(4, 20)  # the periods after the start-up's fixes (due up to ~3 periods + TTFF in)
    per_period = badges / 8
    assert all(0.6 * per_period <= fixes[k] <= 1.4 * per_period for k in steady), [fixes[k] for k in steady]
    assert max(totals[k] for k in steady) <= 1.2 * min(totals[k] for k in steady), [totals[k] for k in steady]
    assert sum(fixes[k] for k in range(3)) >= 0.9 * 3 * badges  # the start-up stays: a fix in each of its first 3


class _FirstConnectionSlow(BaseHTTPRequestHandler):
    """Answers every POST 200 ``processed``; on the first connection accepted, only after
    ``SLOW_S`` (a deployment's busier worker). One handler per keep-alive connection."""

    protocol_version = "HTTP/1.1"
    SLOW_S = 1.0
    accepted = itertools.count()

    def setup(self) -> None:
        super().setup()
        self.slow = next(self.accepted) == 0

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        self.rfile.read(int(self.headers["Content-Length"]))
        if self.slow:
            time.sleep(self.SLOW_S)
        body = b'{"status":"processed"}'
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - http.server's name
        pass


def test_a_slow_connection_holds_up_one_request_not_a_share_of_the_badges() -> None:
    """Badges take whichever connection is free: with one of two connections answering after 1 s,
    the fleet's ~33 uplinks still go out about on schedule (on connections pinned to badge b mod
    2, half the badges queued behind the slow one: 17.8 s for 4 s of schedule)."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), _FirstConnectionSlow)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        run = _simulate("--url", f"http://127.0.0.1:{server.server_address[1]}", "--token", "t", "--badges", "8",
                        "--period-s", "1", "--duration-s", "4", "--connections", "2", "--walks", "1",
                        "--json", "--quiet")
    finally:
        server.shutdown()
        server.server_close()
    assert run.returncode == 0, run.stderr + run.stdout
    summary = json.loads(run.stdout)
    assert summary["acknowledged"] == summary["scheduled"] >= 8 * 4
    slow_share = summary["scheduled"] * _FirstConnectionSlow.SLOW_S / 2
    assert summary["elapsed_s"] < 4 + 3 < slow_share, summary


def test_the_connections_go_to_the_badges_in_the_order_they_asked() -> None:
    """A badge that has just posted and asks again (it is behind) waits behind the badges already
    waiting: nobody catches up at the others' expense."""
    from app.cli.load_client import Connection, Target
    from app.cli.simulate import _Pool

    async def scenario() -> list[str]:
        pool = _Pool([Connection(Target.parse("http://127.0.0.1:9"), {}, 1.0)])
        order: list[str] = []

        async def badge(name: str, times: int) -> None:
            for _ in range(times):
                async with pool.take():
                    order.append(name)
                    await asyncio.sleep(0)

        await asyncio.gather(badge("a", 3), badge("b", 2), badge("c", 2))
        return order

    assert asyncio.run(scenario()) == ["a", "b", "c", "a", "b", "c", "a"]


def test_bad_options_are_one_line_usage_errors() -> None:
    run = _simulate("--url", "http://127.0.0.1:9", "--token", "t", "--period-s", "0.1")
    assert run.returncode == 2 and run.stderr.strip() == (
        "badgetrack simulate: --period-s must be at least 1 and --duration-s positive")
