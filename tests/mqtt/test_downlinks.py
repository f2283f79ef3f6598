"""DownlinkSender against real endpoints: a TTS push stand-in over HTTP and the real MQTT broker."""

from __future__ import annotations

import base64
import json
import time
from datetime import UTC, datetime

import pytest
from sqlalchemy import select

from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge
from app.notify.downlinks import DownlinkDeliveryError, DownlinkRoute, DownlinkSender, NoDownlinkRoute
from app.notify.mqtt import MqttOptions
from app.pipeline.ingest import Pipeline
from app.receive.mqtt import MqttIngestService
from app.settings import Settings
from fusion.uplink import Segment, Uplink
from ingest.codec import Alert, AlertCode, FixNow, decode_downlink, encode_downlink, encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.live_server import free_port
from tests.mqtt.broker import broker_options, forget_session, publish, subscriber, unique
from tests.mqtt.stand_in import LOOPBACK_PUSH_POLICY, tts_push_endpoint

DEV_EUI = "0004a30b001c0530"
PAYLOAD = encode_downlink([FixNow(), Alert(AlertCode.RESTRICTED_ZONE)])  # 020401 in vectors.json


def test_bad_routes_are_refused_before_anything_is_sent() -> None:
    sender = DownlinkSender(push_policy=LOOPBACK_PUSH_POLICY)
    try:
        with pytest.raises(NoDownlinkRoute, match="not uplinked"):
            sender.send(DownlinkRoute(DEV_EUI, None, None), PAYLOAD)
        with pytest.raises(NoDownlinkRoute, match="not http"):
            sender.send(DownlinkRoute(DEV_EUI, "ttn", "a", push_url="file:///etc/passwd"), PAYLOAD)
        with pytest.raises(NoDownlinkRoute, match="not a The Things Stack push endpoint"):
            sender.send(DownlinkRoute(DEV_EUI, "ttn", "a", push_url="http://169.254.169.254/latest/meta-data"), PAYLOAD)
        with pytest.raises(NoDownlinkRoute, match="MQTT broker"):
            sender.send(DownlinkRoute(DEV_EUI, "chirpstack", "app-1"), PAYLOAD)
        with pytest.raises(NoDownlinkRoute, match="application id"):
            sender.send(DownlinkRoute(DEV_EUI, "chirpstack", None), PAYLOAD)
    finally:
        sender.close()


def test_ttn_downlink_reaches_the_push_url_with_the_api_key() -> None:
    with tts_push_endpoint() as tts:
        push_url = f"{tts.base_url}/api/v3/as/applications/site-badges/webhooks/bt/devices/badge-1/down/push"
        route = DownlinkRoute(DEV_EUI, "ttn", "site-badges", push_url=push_url, api_key="NNSXS.TESTKEY")
        sender = DownlinkSender(push_policy=LOOPBACK_PUSH_POLICY)
        try:
            result = sender.send(route, PAYLOAD)
        finally:
            sender.close()
    assert len(tts.requests) == 1
    request = tts.requests[0]
    assert request.path == "/api/v3/as/applications/site-badges/webhooks/bt/devices/badge-1/down/push"
    assert request.headers["authorization"] == "Bearer NNSXS.TESTKEY"
    assert request.headers["content-type"] == "application/json"
    (downlink,) = request.json()["downlinks"]
    assert downlink["f_port"] == 2
    assert base64.b64decode(downlink["frm_payload"]) == bytes.fromhex("020401")
    assert result.network == "ttn" and result.payload_hex == "020401" and "TESTKEY" not in result.destination


def test_ttn_refusal_and_unreachable_server_are_delivery_errors() -> None:
    with tts_push_endpoint() as tts:
        tts.answer_status = 403
        sender = DownlinkSender(push_policy=LOOPBACK_PUSH_POLICY)
        try:
            with pytest.raises(DownlinkDeliveryError, match="HTTP 403"):
                push_url = f"{tts.base_url}/api/v3/as/applications/a/webhooks/bt/devices/d/down/push"
                sender.send(DownlinkRoute(DEV_EUI, "ttn", "a", push_url=push_url, api_key="k"), PAYLOAD)
            closed = f"http://127.0.0.1:{free_port()}/api/v3/as/applications/a/webhooks/bt/devices/d/down/push"
            with pytest.raises(DownlinkDeliveryError, match="unreachable"):
                sender.send(DownlinkRoute(DEV_EUI, "ttn", "a", push_url=closed, api_key="k"), PAYLOAD)
        finally:
            sender.close()
        assert len(tts.requests) == 1


def test_chirpstack_downlink_lands_on_the_broker() -> None:
    options = broker_options()
    application_id = unique("app")
    topic = f"application/{application_id}/device/{DEV_EUI}/command/down"
    with subscriber(options, topic) as received:
        result = DownlinkSender(mqtt=options).send(DownlinkRoute(DEV_EUI, "chirpstack", application_id), PAYLOAD)
        message = received.get(timeout=10)
    assert message.topic == topic and result.destination == topic
    body = json.loads(message.payload)
    assert body["devEui"] == DEV_EUI and body["fPort"] == 2
    assert list(decode_downlink(base64.b64decode(body["data"]))) == [FixNow(), Alert(AlertCode.RESTRICTED_ZONE)]


def test_chirpstack_downlink_with_the_broker_down_is_a_delivery_error() -> None:
    options = MqttOptions(host="127.0.0.1", port=free_port())
    with pytest.raises(DownlinkDeliveryError, match="unreachable"):
        DownlinkSender(mqtt=options, timeout_s=2).send(DownlinkRoute(DEV_EUI, "chirpstack", "app-1"), PAYLOAD)


def test_ttn_badge_seen_only_over_mqtt_gets_its_downlink_on_the_push_topic(database_url: str) -> None:
    """No X-Downlink-Push over MQTT: the uplink's own topic names the device's downlink queue,
    v3/{app}@{tenant}/devices/{dev}/down/push, where The Things Stack takes the push body."""
    options = broker_options(client_id=unique("bt-mqtt"))
    application_id, device_id = unique("tts-app"), unique("badge")
    payload = encode_uplink(Uplink(t0=int(time.time()) - 60, segments=(Segment(9, 4.8, 6.9, 1.0),)))
    body = ttn_uplink_body(dev_eui=DEV_EUI, f_cnt=1, received_at=datetime.now(UTC), payload=payload,
                           application_id=application_id, device_id=device_id)
    up_topic = f"v3/{application_id}@ttn/devices/{device_id}/up"
    push_topic = f"v3/{application_id}@ttn/devices/{device_id}/down/push"
    engine = make_engine(database_url)
    pipeline = Pipeline(make_session_factory(engine), Settings(DATABASE_URL=database_url))
    service = MqttIngestService(pipeline, options, [f"v3/{application_id}@ttn/devices/+/#"])
    service.start()
    try:
        assert service.wait_subscribed(10.0)
        publish(options, [(up_topic, json.dumps(body).encode())])
        deadline = time.monotonic() + 20
        badge = None
        while badge is None or badge.downlink_mqtt_topic is None:
            assert time.monotonic() < deadline, "the uplink was not ingested"
            time.sleep(0.05)
            with make_session_factory(engine)() as session:
                badge = session.scalars(select(Badge).where(Badge.dev_eui == DEV_EUI)).one_or_none()
        route = DownlinkRoute.from_badge(badge)
        assert route.push_url is None and route.mqtt_topic == push_topic
        sender = DownlinkSender(mqtt=options)
        with subscriber(options, push_topic) as received:
            result = sender.send(route, PAYLOAD)
            message = received.get(timeout=10)
        sender.close()
    finally:
        service.stop()
        engine.dispose()
        forget_session(options)
    assert message.topic == push_topic and result.destination == push_topic and result.network == "ttn"
    (downlink,) = json.loads(message.payload)["downlinks"]
    assert downlink["f_port"] == 2 and downlink["priority"] == "NORMAL"
    assert list(decode_downlink(base64.b64decode(downlink["frm_payload"]))) == [
        FixNow(), Alert(AlertCode.RESTRICTED_ZONE)
    ]


def test_ttn_badge_without_push_url_or_topic_or_broker_is_refused() -> None:
    sender = DownlinkSender()
    topic = "v3/site-badges@ttn/devices/badge-1/down/push"
    try:
        with pytest.raises(NoDownlinkRoute, match="X-Downlink-Push URL or MQTT push topic"):
            sender.send(DownlinkRoute(DEV_EUI, "ttn", "site-badges"), PAYLOAD)
        with pytest.raises(NoDownlinkRoute, match="MQTT broker"):
            sender.send(DownlinkRoute(DEV_EUI, "ttn", "site-badges", mqtt_topic=topic), PAYLOAD)
    finally:
        sender.close()
