"""Issue #3 "Done when": simulated 30-minute walks delivered as TTS webhooks, as ChirpStack HTTP
events and over MQTT, with duplicates, late (shuffled) deliveries, one malformed payload and one
malformed body, to a real server on loopback; the stored track must equal in-order processing of
the clean stream by a fresh :class:`BadgeFilter` (times exactly, lat/lon to 1e-9 degrees, heading
and accuracy to their stored float32 precision).
"""

from __future__ import annotations

import json
import random
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from sqlalchemy import func, select

from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge, NetworkEventRecord
from app.db.models import Uplink as UplinkRow
from app.pipeline.ingest import Pipeline
from app.receive.mqtt import MqttIngestService
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.simulator import fleet_scenario, simulate
from fusion.uplink import Uplink
from ingest.chirpstack import chirpstack_up_body
from ingest.codec import decode_uplink, encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import ORIGIN, Server
from tests.mqtt.broker import broker_options, forget_session, publish, unique

WALK_S = 1800.0
BROKEN_PAYLOAD = bytes.fromhex("2065ad7a0000")  # vectors.json "wrong version"


@dataclass(frozen=True)
class Delivery:
    f_cnt: int
    payload: bytes
    expect: str  # the IngestOutcome status this delivery must get


def _clean_stream(index: int) -> list[Uplink]:
    """A simulated 30-minute walk that ended a minute ago (the pipeline checks t0 against now)."""
    start_s = int(time.time() - WALK_S - 60.0)
    walk = simulate(fleet_scenario(index, WALK_S), 7000 + index, start_time_s=start_s, frame=LocalFrame(*ORIGIN))
    assert len(walk.uplinks) > 100
    return walk.uplinks


def _deliveries(uplinks: list[Uplink], rng: random.Random) -> list[Delivery]:
    """The clean stream as a network server might deliver it: reordered, repeated, one broken."""
    # The badge re-joins after 90 uplinks: its frame counter starts again at 0 (same counters,
    # different payloads: not duplicates).
    clean = [Delivery(n if n < 90 else n - 90, encode_uplink(uplink), "processed") for n, uplink in enumerate(uplinks)]
    order = list(clean)
    # Local reordering: within blocks of 5, any order (a few uplinks up to minutes late).
    for start in range(0, len(order), 5):
        block = order[start : start + 5]
        rng.shuffle(block)
        order[start : start + 5] = block
    # Very late deliveries: a gateway's backlog arriving at the very end (up to ~25 min late).
    late = rng.sample(order[5:-5], 4)
    order = [d for d in order if d not in late] + late
    # Retries of already-delivered uplinks, at random later positions.
    for original in rng.sample(clean, 15):
        position = order.index(original)
        order.insert(rng.randint(position + 1, len(order)), Delivery(original.f_cnt, original.payload, "duplicate"))
    order.insert(len(order) // 2, Delivery(len(clean) + 100, BROKEN_PAYLOAD, "decode_error"))
    return order


def _expected_track(uplinks: list[Uplink]) -> dict[str, np.ndarray]:
    """In-order processing of the clean stream (sorted by badge time) by one fresh filter."""
    frame = LocalFrame(*ORIGIN)
    ekf = BadgeFilter()
    parts = [ekf.process(decode_uplink(encode_uplink(u)), frame).points for u in sorted(uplinks, key=lambda u: u.t0)]
    time_s = np.concatenate([p.time_s for p in parts])
    north_m = np.concatenate([p.north_m for p in parts])
    east_m = np.concatenate([p.east_m for p in parts])
    lat_deg, lon_deg = frame.to_geodetic(north_m, east_m)
    return {
        "time_s": time_s,
        "lat_deg": np.asarray(lat_deg),
        "lon_deg": np.asarray(lon_deg),
        "heading_deg": np.degrees(np.concatenate([p.heading_rad for p in parts])).astype(np.float32),
        "accuracy_m": np.concatenate([p.accuracy_m for p in parts]).astype(np.float32),
    }


def _check_stored(server: Server, dev_eui: str, uplinks: list[Uplink]) -> None:
    from app.tracks.reads import read_track

    engine = make_engine(server.settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            badge = session.scalar(select(Badge).where(Badge.dev_eui == dev_eui))
            assert badge is not None
            statuses = dict(
                session.execute(
                    select(UplinkRow.status, func.count())
                    .where(UplinkRow.badge_id == badge.id)
                    .group_by(UplinkRow.status)
                ).all()
            )
            assert statuses == {"processed": len(uplinks), "decode_error": 1}
            start = datetime.fromtimestamp(uplinks[0].t0, UTC) - timedelta(minutes=1)
            end = datetime.fromtimestamp(uplinks[-1].end_s, UTC) + timedelta(minutes=10)
            stored = read_track(session, badge.id, start, end)
    finally:
        engine.dispose()
    expected = _expected_track(uplinks)
    assert len(stored) == len(expected["time_s"]) > 1000
    np.testing.assert_array_equal(stored.time_s, expected["time_s"])
    np.testing.assert_allclose(stored.lat_deg, expected["lat_deg"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(stored.lon_deg, expected["lon_deg"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(stored.heading_deg, expected["heading_deg"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(stored.accuracy_m, expected["accuracy_m"], rtol=1e-6, atol=1e-6)

    with server.admin() as admin:
        errors = admin.get("/api/v1/uplinks", params={"badge": dev_eui, "status": "decode_error"})
        assert errors.status_code == 200, errors.text
        (item,) = errors.json()["items"]
        assert item["payload_hex"] == BROKEN_PAYLOAD.hex() and item["error"]
        badge_view = admin.get(f"/api/v1/badges/{dev_eui}")
        assert badge_view.status_code == 200


def _seed() -> int:
    seed = secrets.randbelow(2**31)
    print(f"delivery shuffle seed: {seed}")  # reproduce a failure with this seed
    return seed


@pytest.mark.slow
def test_ttn_webhooks_end_to_end(server: Server) -> None:
    dev_eui = secrets.token_hex(8)
    uplinks = _clean_stream(1)
    with server.ingest() as client:
        malformed = client.post("/api/v1/ingest/ttn", json={"end_device_ids": {"dev_eui": dev_eui}})
        assert malformed.status_code == 422 and malformed.json()["detail"]
        for delivery in _deliveries(uplinks, random.Random(_seed())):
            body = ttn_uplink_body(
                dev_eui=dev_eui, f_cnt=delivery.f_cnt, payload=delivery.payload, received_at=datetime.now(UTC)
            )
            response = client.post("/api/v1/ingest/ttn", json=body)
            assert response.status_code == 200, response.text
            assert response.json()["status"] == delivery.expect, (delivery, response.json())
    _check_stored(server, dev_eui, uplinks)


@pytest.mark.slow
def test_chirpstack_webhooks_end_to_end(server: Server) -> None:
    dev_eui = secrets.token_hex(8)
    uplinks = _clean_stream(2)
    with server.ingest() as client:
        malformed = client.post("/api/v1/ingest/chirpstack", params={"event": "up"}, content=b'{"deviceInfo": ')
        assert malformed.status_code == 400 and "not JSON" in malformed.json()["detail"]
        for delivery in _deliveries(uplinks, random.Random(_seed())):
            body = chirpstack_up_body(
                dev_eui=dev_eui, f_cnt=delivery.f_cnt, payload=delivery.payload, received_at=datetime.now(UTC)
            )
            response = client.post("/api/v1/ingest/chirpstack", params={"event": "up"}, json=body)
            assert response.status_code == 200, response.text
            assert response.json()["status"] == delivery.expect, (delivery, response.json())
    _check_stored(server, dev_eui, uplinks)


@pytest.mark.slow
def test_mqtt_end_to_end(server: Server) -> None:
    dev_eui = secrets.token_hex(8)
    application_id = unique("e2e-app")
    client_id = unique("bt-e2e")
    options = broker_options(client_id=client_id, workers=2)
    uplinks = _clean_stream(3)
    topic = f"application/{application_id}/device/{dev_eui}/event/up"
    deliveries = _deliveries(uplinks, random.Random(_seed()))
    messages = [
        (
            topic,
            json.dumps(
                chirpstack_up_body(
                    dev_eui=dev_eui,
                    f_cnt=d.f_cnt,
                    payload=d.payload,
                    received_at=datetime.now(UTC),
                    application_id=application_id,
                )
            ).encode(),
        )
        for d in deliveries
    ]
    messages.insert(len(messages) // 3, (topic, b'{"deviceInfo": '))  # the malformed body

    engine = make_engine(server.settings.database_url)
    outcomes: list[str] = []
    service = MqttIngestService(
        Pipeline(make_session_factory(engine), server.settings),
        options,
        topics=[f"application/{application_id}/device/+/event/+"],
        on_outcome=lambda outcome: outcomes.append(outcome.status),
    )
    service.start()
    try:
        assert service.wait_subscribed(10.0), "no SUBACK from the broker"
        publish(options, messages)
        deadline = time.monotonic() + 45.0
        while time.monotonic() < deadline:
            counters = service.counters()
            if counters["processed"] + counters["invalid"] >= len(messages):
                break
            time.sleep(0.05)
        counters = service.counters()
    finally:
        service.stop()
        engine.dispose()
        forget_session(options)
    assert counters == {
        "received": len(messages),
        "processed": len(deliveries),
        "invalid": 1,
        "not_ours": 0,
        "failed": 0,
    }
    # ...and the malformed body, kept as an "invalid" network event.
    assert sorted(outcomes) == sorted([d.expect for d in deliveries] + ["event"])
    _check_stored(server, dev_eui, uplinks)
    check = make_engine(server.settings.database_url)
    try:
        with make_session_factory(check)() as session:
            invalid = session.scalars(
                select(NetworkEventRecord)
                .where(NetworkEventRecord.event == "invalid", NetworkEventRecord.dev_eui == dev_eui)
            ).all()
    finally:
        check.dispose()
    assert len(invalid) == 1 and invalid[0].raw["topic"] == topic and invalid[0].raw["error"]


@pytest.mark.slow
def test_concurrent_webhooks_for_the_same_badges_end_to_end(server: Server) -> None:
    """Network servers post in parallel (several webhook workers, two integrations): deliveries
    of one badge race each other; per-badge serialisation must still give the in-order track."""
    import itertools
    import queue
    import threading

    walks = {secrets.token_hex(8): _clean_stream(10 + n) for n in range(2)}
    work: queue.Queue[tuple[str, Delivery]] = queue.Queue()
    rng = random.Random(_seed())
    streams = [[(eui, d) for d in _deliveries(uplinks, rng)] for eui, uplinks in walks.items()]
    for pair in itertools.zip_longest(*streams):  # the badges' deliveries interleaved
        for item in pair:
            if item is not None:
                work.put(item)
    statuses: list[tuple[Delivery, int, str]] = []
    lock = threading.Lock()

    def post() -> None:
        with server.ingest() as client:
            while True:
                try:
                    dev_eui, delivery = work.get_nowait()
                except queue.Empty:
                    return
                body = ttn_uplink_body(
                    dev_eui=dev_eui, f_cnt=delivery.f_cnt, payload=delivery.payload, received_at=datetime.now(UTC)
                )
                response = client.post("/api/v1/ingest/ttn", json=body)
                with lock:
                    statuses.append((delivery, response.status_code, response.json().get("status")))

    threads = [threading.Thread(target=post) for _ in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert all(code == 200 for _, code, _ in statuses), [s for s in statuses if s[1] != 200][:3]
    # A retry may overtake its original under concurrency: then the retry is stored and the
    # original is the duplicate. Per (badge, f_cnt) exactly one delivery is stored.
    assert len(statuses) == sum(len(s) for s in streams)
    assert sum(1 for _, _, status in statuses if status == "duplicate") == sum(
        1 for stream in streams for _, d in stream if d.expect == "duplicate"
    )
    for dev_eui, uplinks in walks.items():
        _check_stored(server, dev_eui, uplinks)
