"""Scale-out stores what one process stores (issue 11: "two ``serve`` workers and two ``mqtt``
processes: the same stored tracks as one process").

One fleet of simulated walks, as ChirpStack ``up`` events (the same JSON over HTTP and MQTT, as
a ChirpStack with both integrations enabled sends it), is ingested

(a) by one process, every uplink once, in order: ``create_app`` on loopback, on SQLite and on
    PostgreSQL;
(b) by ``badgetrack serve --workers 2`` (HTTP, several keep-alive connections, held by both
    workers) and two ``badgetrack mqtt`` processes sharing one subscription
    (``BADGETRACK_MQTT_SHARE_GROUP``) on the real Mosquitto, all four at once on one PostgreSQL
    database: each uplink goes by HTTP, by MQTT or by both (a duplicate that two processes see
    at the same moment), each path's order shuffled within a few rounds, so a badge's uplinks
    are processed by different processes concurrently and partly late (the replay).

Then (b) must hold exactly the raw uplink rows of (a), each once, and per badge the same track,
array for array (time, lat, lon, accuracy, heading), and the same newest position and filter
state. The badge row lock and the canonical-order replay are what make that true.
"""

from __future__ import annotations

import http.client
import json
import os
import random
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

from app.cli.simulate import SimulateOptions, fleet_schedule
from app.common.time import as_utc
from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.db.models import Badge, Uplink
from app.tracks.reads import read_track
from ingest.chirpstack import chirpstack_up_body
from tests.conftest import backend_database
from tests.databases import stored_uplinks
from tests.e2e.conftest import ORIGIN, CliRun, badgetrack_cli, serve
from tests.live_server import free_port
from tests.mqtt.broker import broker_options, broker_url, forget_session, publish, unique
from tests.ops.cli import REPO, cli_env

BADGES = 6
HTTP_CONNECTIONS = 4
_FLEET = SimulateOptions(url="http://unused", token="unused", badges=BADGES, period_s=30.0, duration_s=420.0,
                         walks=BADGES, dev_eui_prefix="70b3d5499c")
_PATH = "/api/v1/ingest/chirpstack?event=up"
_TRACK_FIELDS = ("time_s", "lat_deg", "lon_deg", "accuracy_m", "heading_deg")
_BADGE_FIELDS = ("position_time", "position_lat", "position_lon", "position_accuracy_m", "position_heading_deg",
                 "filter_state", "filter_time_s", "filter_t0", "last_fix_at")


@dataclass(frozen=True)
class Delivery:
    """One uplink of one badge: its round (the badge's n-th uplink) and its ChirpStack body."""

    dev_eui: str
    round: int
    body: bytes


def _fleet(application_id: str) -> list[Delivery]:
    """Every badge's uplinks in order (all badges' n-th, then the (n+1)-th), built once so that
    every run stores byte-identical raw messages."""
    schedule = fleet_schedule(_FLEET, int(time.time()) - 3600)
    rounds = min(len(uplinks) for uplinks in schedule)
    received_at = datetime.now(UTC)
    return [
        Delivery(_FLEET.dev_eui(b), n, json.dumps(chirpstack_up_body(
            dev_eui=_FLEET.dev_eui(b), f_cnt=schedule[b][n].f_cnt, payload=schedule[b][n].payload,
            received_at=received_at, application_id=application_id)).encode())
        for n in range(rounds) for b in range(BADGES)
    ]


def _split(fleet: list[Delivery], seed: int) -> tuple[list[Delivery], list[Delivery]]:
    """(HTTP's, MQTT's): each uplink by one path or (one in eight) by both, each path's order
    shuffled within about two rounds (a badge's uplink may come after its next two)."""
    rng = random.Random(seed)
    http_part: list[tuple[float, Delivery]] = []
    mqtt_part: list[tuple[float, Delivery]] = []
    for delivery in fleet:
        draw = rng.random()
        if draw < 0.125 or draw >= 0.5625:
            http_part.append((delivery.round + rng.uniform(0, 2.5), delivery))
        if draw < 0.5625:
            mqtt_part.append((delivery.round + rng.uniform(0, 2.5), delivery))
    return [d for _, d in sorted(http_part, key=lambda x: x[0])], [d for _, d in sorted(mqtt_part, key=lambda x: x[0])]


def _stored(url: str) -> tuple[list[tuple[Any, ...]], dict[str, dict[str, Any]]]:
    """(every raw uplink row as comparable values, sorted; per DevEUI the track arrays and the
    badge row's position and filter fields)."""
    engine = make_engine(url)
    start, end = datetime(2000, 1, 1, tzinfo=UTC), datetime(2100, 1, 1, tzinfo=UTC)
    try:
        with make_session_factory(engine)() as session:
            dev_euis = {row.id: row.dev_eui for row in session.execute(select(Badge.id, Badge.dev_eui))}
            rows = sorted(
                (dev_euis.get(u.badge_id), u.f_cnt, u.day, u.dedup_key, u.status, u.error, u.t0, u.t_end,
                 bytes(u.payload), json.dumps(u.raw, sort_keys=True), as_utc(u.received_at), u.network)
                for u in session.scalars(select(Uplink))
            )
            badges = {}
            for badge in session.scalars(select(Badge)):
                arrays = read_track(session, badge.id, start, end)
                fields = {name: getattr(badge, name) for name in _BADGE_FIELDS}
                for name in ("position_time", "last_fix_at"):
                    fields[name] = as_utc(fields[name]) if fields[name] is not None else None
                badges[badge.dev_eui] = {"track": {name: getattr(arrays, name) for name in _TRACK_FIELDS}, **fields}
    finally:
        engine.dispose()
    return rows, badges


def _one_process(url: str, fleet: list[Delivery]) -> None:
    """(a): one server process, every uplink once, in order, one after the other."""
    with serve(url) as server, server.ingest() as client:
        for delivery in fleet:
            response = client.post(_PATH, content=delivery.body, headers={"Content-Type": "application/json"})
            assert response.status_code == 200 and response.json()["status"] == "processed", response.text


# ------------------------------------------------------------------------------------- (b)


def _listening_pid(local_port: int, server_port: int, pids: list[int]) -> int | None:
    """Which of ``pids`` holds the server end of the loopback connection from ``local_port``."""
    inode = None
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, remote = fields[1], fields[2]
            if int(local.rsplit(":", 1)[1], 16) == server_port and int(remote.rsplit(":", 1)[1], 16) == local_port:
                inode = fields[9]
    if inode is None:
        return None
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                if os.readlink(fd) == f"socket:[{inode}]":
                    return pid
            except OSError:
                continue
    return None


def _worker_pids(run: CliRun) -> list[int]:
    return [int(pid) for pid in re.findall(r"Started server process \[(\d+)\]", run.stderr)
            if int(pid) != run.process.pid]


def _connections_on_both_workers(port: int, workers: list[int]) -> list[http.client.HTTPConnection]:
    """Keep-alive connections, opened until both workers hold some (the kernel hands each new
    connection to whichever worker accepts first)."""
    per_worker = HTTP_CONNECTIONS // len(workers)
    connections: list[http.client.HTTPConnection] = []
    held = dict.fromkeys(workers, 0)
    for _ in range(60):
        if min(held.values()) >= per_worker:
            break
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        connection.request("GET", "/healthz")
        connection.getresponse().read()
        assert connection.sock is not None
        pid = _listening_pid(connection.sock.getsockname()[1], port, workers)
        if pid is None or held[pid] >= per_worker:
            connection.close()
            continue
        held[pid] += 1
        connections.append(connection)
    assert min(held.values()) >= per_worker, f"connections per worker: {held}"
    return connections


def _post_all(connection: http.client.HTTPConnection, token: str, deliveries: list[Delivery],
              answers: list[tuple[int, str]]) -> None:
    """Each delivery until it is answered other than 503, as a network server retries (the outage
    guard answers 503 when an ingest passes its deadline, e.g. a worker's first one compiling the
    filter on a loaded machine; the retry of one stored meanwhile is a duplicate)."""
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    for delivery in deliveries:
        for _attempt in range(10):
            connection.request("POST", _PATH, body=delivery.body, headers=headers)
            response = connection.getresponse()
            text = response.read().decode()
            if response.status != 503:
                break
            time.sleep(0.2)
        answers.append((response.status, json.loads(text).get("status", text) if response.status == 200 else text))


@contextmanager
def _scaled_out(url: str, application_id: str, group: str, token: str,
                meanwhile: Callable[[], None]) -> Iterator[tuple[int, CliRun, list[CliRun]]]:
    """``serve --workers 2`` and two ``mqtt`` processes sharing ``group``, all started at once;
    ``meanwhile`` runs while they start (they take seconds to import and connect)."""
    port = free_port()
    env = cli_env(DATABASE_URL=url, BADGETRACK_ORIGIN=f"{ORIGIN[0]},{ORIGIN[1]}", BADGETRACK_LOG_LEVEL="INFO",
                  BADGETRACK_OFFLINE_CHECK_INTERVAL_S="0", BADGETRACK_INGEST_TOKEN=token,
                  BADGETRACK_MQTT_SHARE_GROUP=group)
    client_ids = [unique("bt-scale-a"), unique("bt-scale-b")]
    with ExitStack() as stack:
        server = stack.enter_context(badgetrack_cli(["serve", "--port", str(port), "--workers", "2"],
                                                    cwd=REPO, env=env))
        consumers = [stack.enter_context(badgetrack_cli(
            ["mqtt", "--url", broker_url(), "--client-id", client_id,
             "--topic", f"application/{application_id}/device/+/event/+"], cwd=REPO, env=env))
            for client_id in client_ids]
        meanwhile()
        deadline = time.monotonic() + 90
        while not (server.stderr.count("Application startup complete") >= 2
                   and all("mqtt subscribed" in run.stderr for run in consumers)):
            alive = all(run.process.poll() is None for run in [server, *consumers])
            assert alive and time.monotonic() < deadline, "\n".join(r.stderr for r in [server, *consumers])
            time.sleep(0.1)
        try:
            yield port, server, consumers
        finally:
            for run in [server, *consumers]:
                run.process.send_signal(signal.SIGTERM)
            for run in [server, *consumers]:
                run.process.wait(timeout=30)
            for client_id in client_ids:
                forget_session(broker_options(client_id=client_id))


def _scaled_run(url: str, fleet: list[Delivery], application_id: str,
                meanwhile: Callable[[], None]) -> tuple[list[tuple[int, str]], list[CliRun]]:
    """(b): the HTTP share over keep-alive connections held by both workers, each connection a
    thread of its own, while the MQTT share is published; until every uplink is stored."""
    token = f"ingest-{unique('scale')}"
    http_part, mqtt_part = _split(fleet, seed=11)
    answers: list[tuple[int, str]] = []
    with _scaled_out(url, application_id, unique("scale"), token, meanwhile) as (port, server, consumers):
        connections = _connections_on_both_workers(port, _worker_pids(server))
        threads = [threading.Thread(target=_post_all, args=(connection, token, http_part[i::len(connections)], answers))
                   for i, connection in enumerate(connections)]
        threads.append(threading.Thread(target=publish, args=(broker_options(), [
            (f"application/{application_id}/device/{d.dev_eui}/event/up", d.body) for d in mqtt_part])))
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120)
        for connection in connections:
            connection.close()
        deadline = time.monotonic() + 120
        while stored_uplinks(url) < len(fleet):
            assert time.monotonic() < deadline, f"{stored_uplinks(url)} of {len(fleet)} stored"
            time.sleep(0.2)
        time.sleep(0.5)  # a duplicate still in flight must not add a row either (checked below)
    assert len(answers) == len(http_part), "an HTTP sender did not finish"
    return answers, [server, *consumers]


def test_two_serve_workers_and_two_mqtt_processes_store_what_one_process_stores(tmp_path: Path) -> None:
    broker_options()  # the broker is part of this test: skipped without it, failed under CI
    application_id = unique("scale")
    fleet = _fleet(application_id)
    assert len(fleet) >= BADGES * 12
    with ExitStack() as stack:
        one_pg = stack.enter_context(backend_database("postgresql", tmp_path))
        scaled = stack.enter_context(backend_database("postgresql", tmp_path))
        one_sqlite = stack.enter_context(backend_database("sqlite", tmp_path))
        for url in (one_pg, scaled, one_sqlite):
            upgrade(url)

        def one_process() -> None:  # (a), while the processes of (b) start
            _one_process(one_pg, fleet)
            _one_process(one_sqlite, fleet)

        answers, runs = _scaled_run(scaled, fleet, application_id, one_process)
        stored = {name: _stored(url) for name, url in (("one", one_pg), ("scaled", scaled), ("sqlite", one_sqlite))}

    for run in runs:
        assert run.process.returncode == 0, run.stderr
    # Both paths and all four processes did part of the work, late uplinks were replayed and the
    # uplinks sent twice were seen as duplicates, not stored twice.
    mqtt_processed = [int(re.findall(r'mqtt stopped".*?processed=(\d+)', run.stderr)[-1]) for run in runs[1:]]
    assert all(count > 0 for count in mqtt_processed), mqtt_processed
    assert {status for status, _ in answers} == {200}, answers
    assert {outcome for _, outcome in answers} <= {"processed", "duplicate"}
    logs = "".join(run.stderr for run in runs)
    assert "late uplink replayed" in logs
    http_part, mqtt_part = _split(fleet, seed=11)
    assert len(http_part) + len(mqtt_part) > len(fleet)  # some went both ways

    rows, badges = stored["one"]
    assert len(rows) == len(fleet) and len({row[3] for row in rows}) == len(fleet)  # each once
    assert {row[4] for row in rows} == {"processed"}
    assert sorted(badges) == sorted({d.dev_eui for d in fleet})
    for name in ("scaled", "sqlite"):
        other_rows, other_badges = stored[name]
        assert other_rows == rows, name
        assert sorted(other_badges) == sorted(badges), name
        for dev_eui, badge in badges.items():
            other = other_badges[dev_eui]
            assert len(badge["track"]["time_s"]) > 10 * 12
            for field in _TRACK_FIELDS:
                np.testing.assert_array_equal(other["track"][field], badge["track"][field],
                                              err_msg=f"{name} {dev_eui} {field}")
            for field in _BADGE_FIELDS:
                assert other[field] == badge[field], f"{name} {dev_eui} {field}"
