"""Ingestion throughput: the pipeline alone (baseline) vs. TTS webhooks over HTTP vs. MQTT.

The target: 10,000 badges uplinking every 30 s is 333 uplinks/s sustained. The same simulated
fleet (``fleet_scenario``, 30-minute walks, in order per badge) goes through

1. ``pipeline``: ``Pipeline.ingest`` called in this process, one thread - the cost of storing
   and filtering, no transport (the baseline the transports are compared against); with
   ``--threads 1,2,4`` also with several worker threads sharing one Pipeline, each owning a
   subset of the badges (different badges in parallel, every badge in order); with
   ``--metrics off,on`` alternately without and with the Prometheus metrics of the pipeline
   (``app.common.metrics``: the two recording calls replaced by no-ops for "off"), the cost of
   instrumentation;
2. ``webhook xN``: ``badgetrack serve`` in a subprocess, N client threads POSTing TTS webhook
   bodies (each badge's uplinks in order from one thread, badges spread over threads), with
   per-request latency;
3. ``mqtt``: ``badgetrack mqtt`` in a subprocess (4 workers), all messages published at QoS 1,
   time until the last one is committed.

4. ``ceiling``: ``bench/ingest_ceiling.py`` (PostgreSQL only): the same uvicorn's empty
   authenticated endpoint vs. the TTS webhook, both driven by wrk, alternately; first-seen and
   steady-state rows apart, as a fraction of the ceiling; an open-loop row at 333 uplinks/s offered;
   CPU ms per uplink of the server and of PostgreSQL; with ``--serve-workers`` per worker count.

Each mode gets a fresh database. Usage::

    .venv/bin/python bench/ingest.py [--badges 24] [--database-url postgresql+psycopg://postgres@127.0.0.1/test]
        [--modes pipeline,webhook,mqtt] [--threads 1,2,4] [--repeat 1] [--metrics on]

``--database-url`` names an admin URL on PostgreSQL (a database per mode is created and
dropped) or is omitted for SQLite files in a temporary directory.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.db.engine import make_engine, make_session_factory  # noqa: E402
from app.db.migrate import upgrade  # noqa: E402
from app.settings import Settings  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import fleet_scenario, simulate  # noqa: E402
from ingest.chirpstack import chirpstack_up_body  # noqa: E402
from ingest.codec import encode_uplink  # noqa: E402
from ingest.ttn import ttn_uplink_body  # noqa: E402
from tests.databases import fresh_postgres_database  # noqa: E402

ORIGIN = (-27.6008, -48.5187)
TARGET_UPLINKS_S = 10_000 / 30.0


def _fleet(badges: int, duration_s: float) -> list[tuple[str, list[bytes]]]:
    start_s = int(time.time() - duration_s - 60)
    frame = LocalFrame(*ORIGIN)
    fleet = []
    for index in range(badges):
        walk = simulate(fleet_scenario(index, duration_s), index, start_time_s=start_s, frame=frame)
        fleet.append((secrets.token_hex(8), [encode_uplink(u) for u in walk.uplinks]))
    return fleet


def _interleaved(fleet: list[tuple[str, list[bytes]]]) -> list[tuple[str, int, bytes]]:
    """(dev_eui, f_cnt, payload) in arrival order: the badges' n-th uplinks, then the (n+1)-th."""
    return sorted(
        ((eui, n, payload) for eui, uplinks in fleet for n, payload in enumerate(uplinks)),
        key=lambda item: (item[1], item[0]),
    )


@contextmanager
def _database(admin_url: str | None, tmp: Path, name: str, geofences: int) -> Iterator[str]:
    if admin_url is None:
        url = f"sqlite:///{tmp / (name + '.db')}"
        upgrade(url)
        add_geofences(url, geofences)
        yield url
        return
    with fresh_postgres_database(admin_url, prefix=f"bt_bench_{name}") as url:
        upgrade(url)
        add_geofences(url, geofences)
        yield url


def _settings(url: str, ingest_token: str) -> Settings:
    return Settings(DATABASE_URL=url, BADGETRACK_INGEST_TOKEN=ingest_token,
                    BADGETRACK_ORIGIN=f"{ORIGIN[0]},{ORIGIN[1]}")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _counter(url: str) -> tuple[Callable[[], int], Callable[[], None]]:
    """A cheap "how many uplinks are stored" probe on one pooled connection, and its closer."""
    from sqlalchemy import func, select

    from app.db.models import Uplink

    engine = make_engine(url)
    factory = make_session_factory(engine)

    def stored() -> int:
        with factory() as session:
            return int(session.scalar(select(func.count()).select_from(Uplink)) or 0)

    return stored, engine.dispose


def add_geofences(url: str, count: int) -> None:
    """``count`` restricted 20 m x 20 m zones on a grid over the fleet's area (the facility's
    alert engine then evaluates every new point against all of them, and badges cross some)."""
    if count <= 0:
        return
    from app.alerts.geometry import local_rectangle
    from app.db.models import Facility, Geofence
    from app.pipeline.facilities import ensure_default_facility
    from fusion.geodesy import LocalFrame

    engine = make_engine(url)
    frame = LocalFrame(*ORIGIN)
    side = max(1, math.ceil(math.sqrt(count)))
    step_m = 300.0 / side
    with make_session_factory(engine)() as session:
        facility = ensure_default_facility(session, _settings(url, "unused"))
        now = datetime.now(UTC)
        for k in range(count):
            north = -150.0 + step_m * (k // side) + 0.5 * step_m
            east = -150.0 + step_m * (k % side) + 0.5 * step_m
            session.add(Geofence(facility_id=facility.id, name=f"zone {k}", kind="restricted",
                                 geometry=local_rectangle(frame, (north - 10.0, north + 10.0),
                                                          (east - 10.0, east + 10.0)),
                                 created_at=now, updated_at=now))
        session.query(Facility).filter(Facility.id == facility.id).update(
            {Facility.geofence_version: Facility.geofence_version + 1})
        session.commit()
    engine.dispose()


@contextmanager
def _metrics(enabled: bool) -> Iterator[None]:
    """The pipeline's metrics as they are, or its two recording calls replaced by no-ops."""
    from app.common import metrics

    recorders = {"record_ingest": metrics.record_ingest, "record_fixes": metrics.record_fixes}
    if not enabled:
        for name in recorders:
            setattr(metrics, name, lambda *args, **kwargs: None)
    try:
        yield
    finally:
        for name, recorder in recorders.items():
            setattr(metrics, name, recorder)


_RECORDING_COST = """
import timeit
from app.common import metrics
calls = 20000
def one_uplink():
    metrics.record_ingest("ttn", "processed", 0.002, 7)
    metrics.record_fixes(used=1, rejected=0, reinitialised=0)
print(timeit.timeit(one_uplink, number=calls) / calls * 1e6)
"""


def recording_cost_us(multiprocess: bool) -> float:
    """Microseconds the metrics of one uplink cost, in a fresh interpreter (the multi-process
    mode is chosen at import, from PROMETHEUS_MULTIPROC_DIR)."""
    env = {key: value for key, value in os.environ.items() if key != "PROMETHEUS_MULTIPROC_DIR"}
    with tempfile.TemporaryDirectory(prefix="bt-bench-metrics-") as directory:
        if multiprocess:
            env["PROMETHEUS_MULTIPROC_DIR"] = directory
        result = subprocess.run([sys.executable, "-c", _RECORDING_COST], cwd=REPO, env=env, capture_output=True,
                                text=True, check=True)
    return float(result.stdout.strip())


def bench_pipeline(url: str, fleet: list[tuple[str, list[bytes]]], threads: int = 1) -> dict[str, float]:
    """``Pipeline.ingest`` in this process; ``threads`` workers share one Pipeline, each owning a
    fixed subset of the badges (badge k -> worker k mod threads), each badge's uplinks in order."""
    from app.pipeline.ingest import Pipeline
    from ingest.ttn import parse_ttn

    engine = make_engine(url)
    pipeline = Pipeline(make_session_factory(engine), _settings(url, "unused"))
    owner = {eui: index % threads for index, (eui, _uplinks) in enumerate(fleet)}
    work: list[list[object]] = [[] for _ in range(threads)]
    for eui, n, payload in _interleaved(fleet):
        work[owner[eui]].append(parse_ttn(ttn_uplink_body(dev_eui=eui, f_cnt=n, payload=payload,
                                                          received_at=datetime.now(UTC)), {}))
    # Warm-up (numba compiles the filter kernel on first use; the servers get the same warm-up).
    warm_eui = secrets.token_hex(8)
    pipeline.ingest(parse_ttn(ttn_uplink_body(dev_eui=warm_eui, f_cnt=0, payload=fleet[0][1][0],
                                              received_at=datetime.now(UTC)), {}))
    latencies: list[float] = []
    lock = threading.Lock()
    failures: list[BaseException] = []

    def run(messages: list[object]) -> None:
        local = []
        try:
            for message in messages:
                t = time.perf_counter()
                pipeline.ingest(message)  # type: ignore[arg-type]
                local.append(time.perf_counter() - t)
        except BaseException as error:  # noqa: BLE001 - reported after join
            failures.append(error)
        with lock:
            latencies.extend(local)

    workers = [threading.Thread(target=run, args=(messages,)) for messages in work]
    started = time.perf_counter()
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    elapsed = time.perf_counter() - started
    engine.dispose()
    if failures:
        raise failures[0]
    return _figures(len(latencies), elapsed, latencies)


def _figures(count: int, elapsed_s: float, latencies_s: list[float]) -> dict[str, float]:
    ordered = sorted(latencies_s)
    return {
        "uplinks": count,
        "seconds": elapsed_s,
        "rate": count / elapsed_s,
        "p50_ms": 1000 * statistics.median(ordered) if ordered else float("nan"),
        "p99_ms": 1000 * ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] if ordered else float("nan"),
    }


def _subprocess(args: list[str], url: str, token: str) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BADGETRACK_")}
    env.update(DATABASE_URL=url, BADGETRACK_INGEST_TOKEN=token, BADGETRACK_LOG_LEVEL="WARNING",
               BADGETRACK_ORIGIN=f"{ORIGIN[0]},{ORIGIN[1]}")
    return subprocess.Popen([sys.executable, "-m", "app.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stop(process: subprocess.Popen[str]) -> None:
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def bench_webhook(url: str, fleet: list[tuple[str, list[bytes]]], clients: int, workers: int = 1) -> dict[str, float]:
    token = secrets.token_urlsafe(16)
    port = _free_port()
    server = _subprocess(["serve", "--port", str(port), "--workers", str(workers)], url, token)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        warm = ttn_uplink_body(dev_eui=secrets.token_hex(8), f_cnt=0, payload=fleet[0][1][0],
                               received_at=datetime.now(UTC))
        while True:
            try:
                httpx.post(f"{base}/api/v1/ingest/ttn", json=warm, headers={"Authorization": f"Bearer {token}"},
                           timeout=60).raise_for_status()
                break
            except httpx.TransportError as error:
                if server.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        "server did not start: " + (server.stderr.read() if server.stderr else "")
                    ) from error
                time.sleep(0.1)
        per_client: list[list[tuple[str, int, bytes]]] = [[] for _ in range(clients)]
        for index, (eui, uplinks) in enumerate(fleet):
            per_client[index % clients].extend((eui, n, p) for n, p in enumerate(uplinks))
        for work in per_client:  # round-robin over the client's badges, each badge in order
            work.sort(key=lambda item: (item[1], item[0]))
        latencies: list[float] = []
        lock = threading.Lock()

        def run(work: list[tuple[str, int, bytes]]) -> None:
            local = []
            with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=60) as client:
                for eui, n, payload in work:
                    body = ttn_uplink_body(dev_eui=eui, f_cnt=n, payload=payload, received_at=datetime.now(UTC))
                    t = time.perf_counter()
                    response = client.post("/api/v1/ingest/ttn", json=body)
                    local.append(time.perf_counter() - t)
                    if response.status_code != 200:
                        raise RuntimeError(response.text)
            with lock:
                latencies.extend(local)

        threads = [threading.Thread(target=run, args=(work,)) for work in per_client]
        started = time.perf_counter()
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        elapsed = time.perf_counter() - started
    finally:
        _stop(server)
    return _figures(len(latencies), elapsed, latencies)


def bench_mqtt(url: str, fleet: list[tuple[str, list[bytes]]], broker: str) -> dict[str, float]:
    import paho.mqtt.client as paho
    from paho.mqtt.enums import CallbackAPIVersion

    from app.notify.mqtt import MqttOptions

    options = MqttOptions.from_url(broker)
    app_id = f"bench-{uuid.uuid4().hex[:8]}"
    client_id = f"bench-ingest-{uuid.uuid4().hex[:8]}"
    service = _subprocess(
        ["mqtt", "--url", broker, "--client-id", client_id, "--topic", f"application/{app_id}/device/+/event/+"],
        url, "unused",
    )
    messages = []
    for eui, n, payload in _interleaved(fleet):
        body = chirpstack_up_body(dev_eui=eui, f_cnt=n, payload=payload, received_at=datetime.now(UTC),
                                  application_id=app_id)
        messages.append((f"application/{app_id}/device/{eui}/event/up", json.dumps(body).encode()))
    _stored, close_counter = _counter(url)
    try:
        # Wait for the subscription: a retained-free probe is not possible, so poll the broker
        # with a ping message until the service has stored it.
        publisher = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"bench-pub-{uuid.uuid4().hex[:8]}")
        publisher.max_inflight_messages_set(1000)
        publisher.connect(options.host, options.port)
        publisher.loop_start()
        probe_eui = secrets.token_hex(8)
        probe = chirpstack_up_body(dev_eui=probe_eui, f_cnt=0, payload=fleet[0][1][0], received_at=datetime.now(UTC),
                                   application_id=app_id)
        deadline = time.monotonic() + 60
        while _stored() == 0:
            publisher.publish(f"application/{app_id}/device/{probe_eui}/event/up", json.dumps(probe), qos=1)
            if time.monotonic() > deadline or service.poll() is not None:
                raise RuntimeError("mqtt service did not start")
            time.sleep(0.5)
        baseline = _stored()
        started = time.perf_counter()
        # Windowed: the broker holds what the service has not acknowledged yet, and Mosquitto
        # drops QoS-1 messages beyond max_queued_messages (default 1000) per client - a burst
        # larger than that would measure the broker's drops, not our throughput.
        sent = 0
        while sent < len(messages):
            stored = _stored() - baseline
            if sent - stored < 500:
                window = messages[sent : sent + 200]
                for info in [publisher.publish(topic, payload, qos=1) for topic, payload in window]:
                    info.wait_for_publish(timeout=60)
                sent += len(window)
            else:
                time.sleep(0.1)
        while _stored() < baseline + len(messages):
            if time.perf_counter() - started > 600:
                raise RuntimeError("mqtt ingestion did not finish")
            time.sleep(0.1)
        elapsed = time.perf_counter() - started
        publisher.disconnect()
        publisher.loop_stop()
    finally:
        close_counter()
        _stop(service)
        cleanup = paho.Client(CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=True)
        cleanup.connect(options.host, options.port)
        cleanup.disconnect()
    return _figures(len(messages), elapsed, [])


def main() -> None:
    faulthandler.dump_traceback_later(float(os.environ.get("BENCH_HANG_S", "900")), exit=True)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--badges", type=int, default=24)
    parser.add_argument("--duration", type=float, default=1800.0, help="badge seconds of walk per badge")
    parser.add_argument("--database-url", default=os.environ.get("BENCH_DATABASE_URL"))
    parser.add_argument("--broker", default=os.environ.get("TEST_MQTT_URL", "mqtt://127.0.0.1:1883"))
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--serve-workers", default="1",
                        help="comma-separated `serve --workers` counts for the webhook rows (e.g. 1,2)")
    parser.add_argument("--threads", default="1",
                        help="comma-separated worker-thread counts for the pipeline mode, e.g. 1,2,4")
    parser.add_argument("--modes", default="pipeline,webhook,mqtt", help="comma-separated subset to run")
    parser.add_argument("--repeat", type=int, default=1, help="pipeline rows per thread count (run alternately)")
    parser.add_argument("--metrics", default="on",
                        help="comma-separated off,on: pipeline rows without/with the Prometheus metrics")
    parser.add_argument("--geofences", type=int, default=0,
                        help="restricted zones on a grid over the fleet's area (alert engine cost)")
    args = parser.parse_args()
    modes = set(args.modes.split(","))
    if "ceiling" in modes:  # its own table first (bench/ingest_ceiling.py)
        from bench.ingest_ceiling import run as run_ceiling

        if not args.database_url:
            raise SystemExit("--modes ceiling needs --database-url (PostgreSQL)")
        run_ceiling(args.database_url, badges=1000, per_badge=4, connections=16, ceiling_s=5.0, repeat=args.repeat,
                    variants=["off", "on"], paced_rates=[TARGET_UPLINKS_S],
                    serve_workers=[int(n) for n in args.serve_workers.split(",")])
        modes.discard("ceiling")
        if not modes:
            return
        print()
    thread_counts = [int(n) for n in args.threads.split(",")]

    fleet = _fleet(args.badges, args.duration)
    total = sum(len(u) for _, u in fleet)
    backend = "postgresql" if args.database_url else "sqlite"
    print(f"bench/ingest.py: {args.badges} badges x {args.duration:.0f} s walks = {total} uplinks, "
          f"backend {backend}, {os.cpu_count()} CPUs; target {TARGET_UPLINKS_S:.0f} uplinks/s "
          f"(10,000 badges, one uplink per 30 s); {args.geofences} geofences; code from {REPO}\n")
    print("| mode | uplinks | seconds | uplinks/s | vs pipeline | p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="bt-bench-") as tmp:
        results: list[tuple[str, dict[str, float]]] = []
        if "pipeline" in modes:
            for run in range(args.repeat):
                for threads in thread_counts:
                    for metrics in args.metrics.split(","):
                        name = f"pipeline{threads}_{metrics}_{run}"
                        with _database(args.database_url, Path(tmp), name, args.geofences) as url, \
                                _metrics(metrics == "on"):
                            label = f"pipeline (in-process, {threads} thread{'s' if threads > 1 else ''})"
                            if args.metrics != "on":
                                label += f", metrics {metrics}"
                            results.append((label, bench_pipeline(url, fleet, threads)))
        if "webhook" in modes:
            for workers in (int(n) for n in args.serve_workers.split(",")):
                with _database(args.database_url, Path(tmp), f"webhook{workers}", args.geofences) as url:
                    label = f"TTS webhook, {args.clients} clients" + (f", {workers} workers" if workers > 1 else "")
                    results.append((label, bench_webhook(url, fleet, args.clients, workers)))
        if "mqtt" in modes:
            with _database(args.database_url, Path(tmp), "mqtt", args.geofences) as url:
                results.append(("MQTT (4 workers)", bench_mqtt(url, fleet, args.broker)))
    base_rate = results[0][1]["rate"]
    for name, figures in results:
        print(f"| {name} | {figures['uplinks']:.0f} | {figures['seconds']:.2f} | {figures['rate']:.0f} | "
              f"{figures['rate'] / base_rate:.2f}x | {figures['p50_ms']:.1f} | {figures['p99_ms']:.1f} |")
    print()
    if "off" in args.metrics.split(","):
        print(f"- metrics recording per uplink: {recording_cost_us(False):.1f} us in one process, "
              f"{recording_cost_us(True):.1f} us in multi-process mode (serve --workers N)")
    for name, figures in results:
        verdict = "PASS" if figures["rate"] >= TARGET_UPLINKS_S else "FAIL"
        print(f"- {verdict} {name}: {figures['rate']:.0f} uplinks/s vs {TARGET_UPLINKS_S:.0f} needed")


if __name__ == "__main__":
    main()
