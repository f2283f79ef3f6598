"""DownlinkSender against real endpoints: a TTS push stand-in over HTTP and the real MQTT broker."""

from __future__ import annotations

import base64
import json

import pytest

from app.notify.downlinks import DownlinkDeliveryError, DownlinkRoute, DownlinkSender, NoDownlinkRoute
from app.notify.mqtt import MqttOptions
from ingest.codec import Alert, AlertCode, FixNow, decode_downlink, encode_downlink
from tests.live_server import free_port
from tests.mqtt.broker import broker_options, subscriber, unique
from tests.mqtt.stand_in import LOOPBACK_PUSH_POLICY, tts_push_endpoint

DEV_EUI = "0004a30b001c0530"
PAYLOAD = encode_downlink([FixNow(), Alert(AlertCode.RESTRICTED_ZONE)])  # 020401 in vectors.json


def test_bad_routes_are_refused_before_anything_is_sent() -> None:
    sender = DownlinkSender(push_policy=LOOPBACK_PUSH_POLICY)
    try:
        with pytest.raises(NoDownlinkRoute, match="not uplinked"):
            sender.send(DownlinkRoute(DEV_EUI, None, None), PAYLOAD)
        with pytest.raises(NoDownlinkRoute, match="X-Downlink-Push"):
            sender.send(DownlinkRoute(DEV_EUI, "ttn", "site-badges"), PAYLOAD)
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
