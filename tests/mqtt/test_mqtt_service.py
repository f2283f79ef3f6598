"""The MQTT ingest loop against the real broker: bad messages, restarts, reconnects, the CLI."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import pytest
from sqlalchemy import func, select

from app.db.engine import make_engine, make_session_factory
from app.db.migrate import upgrade
from app.db.models import Badge, NetworkEventRecord
from app.db.models import Uplink as UplinkRow
from app.notify.mqtt import MqttOptions
from app.pipeline.ingest import Pipeline
from app.receive.mqtt import MqttIngestService, Parser
from app.settings import Settings
from fusion.uplink import Segment, Uplink
from ingest.chirpstack import chirpstack_up_body
from ingest.codec import encode_uplink
from ingest.mqtt_topics import parse_mqtt
from ingest.ttn import ttn_uplink_body
from tests.mqtt.broker import broker_options, forget_session, publish, unique
from tests.mqtt.proxy import TcpProxy

REPO = Path(__file__).resolve().parents[2]


def _payload(offset_s: int = 0) -> bytes:
    t0 = int(time.time()) - 600 + offset_s
    return encode_uplink(Uplink(t0=t0, segments=(Segment(10, 5.0, 7.0, 2.0),)))


def _chirpstack(application_id: str, dev_eui: str, f_cnt: int, payload: bytes | None = None) -> tuple[str, bytes]:
    body = chirpstack_up_body(
        dev_eui=dev_eui,
        f_cnt=f_cnt,
        payload=_payload(10 * f_cnt) if payload is None else payload,
        received_at=datetime.now(UTC),
        application_id=application_id,
    )
    return f"application/{application_id}/device/{dev_eui}/event/up", json.dumps(body).encode()


def _wait(condition: Callable[[], bool], timeout_s: float = 60.0) -> None:
    """Until ``condition`` holds: the deadline is generous (a loaded machine), a pass is quick."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.05)


@contextmanager
def _service(
    database_url: str, options: MqttOptions, topics: list[str], *, cleanup: bool = True, parser: Parser | None = None
) -> Iterator[MqttIngestService]:
    engine = make_engine(database_url)
    pipeline = Pipeline(make_session_factory(engine), Settings(DATABASE_URL=database_url))
    service = MqttIngestService(pipeline, options, topics, parser=parser)
    service.start()
    try:
        yield service
    finally:
        service.stop()
        engine.dispose()
        if cleanup:
            forget_session(options)


def _statuses(database_url: str, dev_eui: str) -> dict[str, int]:
    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            rows = session.execute(
                select(UplinkRow.status, func.count())
                .join(Badge, Badge.id == UplinkRow.badge_id)
                .where(Badge.dev_eui == dev_eui)
                .group_by(UplinkRow.status)
            ).all()
            return dict(rows)  # type: ignore[arg-type]
    finally:
        engine.dispose()


def _invalid_events(database_url: str, application_id: str) -> list[NetworkEventRecord]:
    engine = make_engine(database_url)
    try:
        with make_session_factory(engine)() as session:
            events = session.scalars(select(NetworkEventRecord).where(NetworkEventRecord.event == "invalid")).all()
            return [event for event in events if application_id in event.raw["topic"]]
    finally:
        engine.dispose()


def test_bad_messages_are_logged_and_kept_and_the_loop_goes_on(database_url: str) -> None:
    options = broker_options(client_id=unique("bt-mqtt"))
    app_id, dev_eui, tts_app = unique("app"), secrets.token_hex(8), unique("tts")
    device_id = "badge-" + secrets.token_hex(3)
    tts_up = ttn_uplink_body(
        dev_eui=secrets.token_hex(8), f_cnt=3, payload=_payload(), received_at=datetime.now(UTC),
        application_id=tts_app, device_id=device_id,
    )
    up_topic = f"application/{app_id}/device/{dev_eui}/event/up"
    tts_topic = f"v3/{tts_app}@ttn/devices/{device_id}/up"
    messages = [
        (up_topic, b"\xff\x00 not json"),  # invalid: not JSON (and not UTF-8)
        (up_topic, b"[1, 2]"),  # invalid: not an object
        (up_topic, _chirpstack(app_id, "00" * 8, 0)[1]),  # invalid: body's devEui is not the topic's
        (tts_topic, b"{}"),  # invalid: not a TTS message
        (f"application/{app_id}/device/{dev_eui}/command/down", b'{"devEui": "x"}'),  # not ours
        _chirpstack(app_id, dev_eui, 1, payload=bytes.fromhex("2065ad7a0000")),  # decode_error, stored
        _chirpstack(app_id, dev_eui, 2),  # good
        (tts_topic, json.dumps(tts_up).encode()),  # good, TTS
    ]
    topics = [f"application/{app_id}/#", f"v3/{tts_app}@ttn/devices/+/#"]
    with _service(database_url, options, topics) as service:
        assert service.wait_subscribed(10.0)
        publish(options, messages)
        _wait(lambda: service.counters()["received"] == len(messages) and sum(
            service.counters()[k] for k in ("processed", "invalid", "not_ours", "failed")) == len(messages))
        counters = service.counters()
    assert counters == {"received": 8, "processed": 3, "invalid": 4, "not_ours": 1, "failed": 0}
    assert _statuses(database_url, dev_eui) == {"decode_error": 1, "processed": 1}
    assert _statuses(database_url, tts_up["end_device_ids"]["dev_eui"].lower()) == {"processed": 1}
    invalid = _invalid_events(database_url, app_id) + _invalid_events(database_url, tts_app)
    assert len(invalid) == 4
    assert {event.raw["topic"] for event in invalid} == {up_topic, tts_topic}
    assert any("payload_base64" in event.raw for event in invalid)  # the non-UTF-8 one, kept losslessly


def test_a_message_that_hits_a_bug_is_kept_raw_and_does_not_stall_the_loop(database_url: str) -> None:
    options = broker_options(client_id=unique("bt-mqtt"))
    app_id, dev_eui = unique("app"), secrets.token_hex(8)
    poison_topic, poison = _chirpstack(app_id, dev_eui, 0)

    def parser_with_a_bug(topic: str, payload: bytes):  # fault injection into the real parser
        if payload == poison:
            raise RuntimeError("bug triggered by this message")
        return parse_mqtt(topic, payload)

    topics = [f"application/{app_id}/device/+/event/+"]
    with _service(database_url, options, topics, parser=parser_with_a_bug) as service:
        assert service.wait_subscribed(10.0)
        publish(options, [(poison_topic, poison), _chirpstack(app_id, dev_eui, 1)])
        _wait(lambda: service.counters()["failed"] == 1 and service.counters()["processed"] == 1)
    assert _statuses(database_url, dev_eui) == {"processed": 1}
    (kept,) = _invalid_events(database_url, app_id)
    assert "bug triggered" in kept.raw["error"] and json.loads(kept.raw["payload_text"])["fCnt"] == 0


def test_a_database_that_is_not_ready_is_waited_for(tmp_path: Path) -> None:
    database_url = f"sqlite:///{tmp_path / 'late.db'}"  # no schema yet: every insert fails
    options = broker_options(client_id=unique("bt-mqtt"))
    app_id, dev_eui = unique("app"), secrets.token_hex(8)
    with _service(database_url, options, [f"application/{app_id}/device/+/event/+"]) as service:
        assert service.wait_subscribed(10.0)
        publish(options, [_chirpstack(app_id, dev_eui, 0)])
        time.sleep(1.0)
        assert service.counters()["processed"] == 0 and service.counters()["received"] == 1
        upgrade(database_url)  # the database comes up: the retry (with backoff) gets through
        _wait(lambda: service.counters()["processed"] == 1, 15.0)
    assert _statuses(database_url, dev_eui) == {"processed": 1}


def test_messages_published_while_stopped_arrive_after_restart(database_url: str) -> None:
    options = broker_options(client_id=unique("bt-mqtt"))
    app_id, dev_eui = unique("app"), secrets.token_hex(8)
    topics = [f"application/{app_id}/device/+/event/+"]
    with _service(database_url, options, topics, cleanup=False) as service:
        assert service.wait_subscribed(10.0)
    # Down: the broker queues QoS-1 messages for the persistent session.
    publish(options, [_chirpstack(app_id, dev_eui, n) for n in range(5)])
    with _service(database_url, options, topics) as service:
        _wait(lambda: service.counters()["processed"] == 5)
    assert _statuses(database_url, dev_eui) == {"processed": 5}


def test_reconnects_with_backoff_when_the_broker_goes_away(tmp_path: Path) -> None:
    # About the broker link only: one backend is enough.
    database_url = f"sqlite:///{tmp_path / 'reconnect.db'}"
    upgrade(database_url)
    real = broker_options()
    proxy = TcpProxy((real.host, real.port))
    options = MqttOptions(host="127.0.0.1", port=proxy.port, client_id=unique("bt-mqtt"), workers=2)
    app_id, dev_eui = unique("app"), secrets.token_hex(8)
    topics = [f"application/{app_id}/device/+/event/+"]
    try:
        with _service(database_url, options, topics) as service:
            # The broker is unreachable at start: the loop keeps trying instead of failing.
            assert not service.wait_subscribed(1.5)
            proxy.start()
            assert service.wait_subscribed(10.0)
            publish(real, [_chirpstack(app_id, dev_eui, 0)])
            _wait(lambda: service.counters()["processed"] == 1)
            proxy.cut()
            _wait(lambda: not service.subscribed.is_set(), 10.0)
            publish(real, [_chirpstack(app_id, dev_eui, 1)])  # queued by the broker meanwhile
            proxy.start()
            assert service.wait_subscribed(15.0)
            _wait(lambda: service.counters()["processed"] == 2)
            assert proxy.connections >= 2
    finally:
        proxy.cut()
    assert _statuses(database_url, dev_eui) == {"processed": 2}


def test_cli_mqtt_runs_until_a_signal_and_exits_cleanly(database_url: str) -> None:
    # Both stop signals, one per backend (each run is a subprocess start: keep the suite quick).
    stop_signal = signal.SIGINT if database_url.startswith("sqlite") else signal.SIGTERM
    options = broker_options(client_id=unique("bt-cli"))
    app_id, dev_eui = unique("app"), secrets.token_hex(8)
    env = {**os.environ, "DATABASE_URL": database_url, "BADGETRACK_LOG_LEVEL": "INFO"}
    command = [
        sys.executable, "-m", "app.cli", "mqtt",
        "--url", f"mqtt://{options.host}:{options.port}",
        "--client-id", options.client_id,
        "--topic", f"application/{app_id}/device/+/event/+",
    ]
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert process.stderr is not None
        for line in process.stderr:
            if "mqtt subscribed" in line:
                break
        else:
            pytest.fail(f"badgetrack mqtt exited early: {process.wait()}")
        publish(options, [_chirpstack(app_id, dev_eui, 0), _chirpstack(app_id, dev_eui, 1)])
        _wait(lambda: _statuses(database_url, dev_eui) == {"processed": 2})
        process.send_signal(stop_signal)
        # Not a bound on the stop (tests/ops/test_mqtt_outage.py stops it under load): the workers
        # get 15 s, then the interpreter's exit takes seconds more on a loaded machine.
        _, rest = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        forget_session(options)
    assert process.returncode == 0, rest
    assert "Traceback" not in rest and "mqtt stopped" in rest
