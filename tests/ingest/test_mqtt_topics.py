"""MQTT topics of ChirpStack and The Things Stack: ours are parsed, others ignored."""

from __future__ import annotations

import json

import pytest

from ingest.messages import MessageError, NetworkEvent, NetworkUplink
from ingest.mqtt_topics import CHIRPSTACK_SUBSCRIPTION, TTS_SUBSCRIPTION, parse_mqtt
from ingest.ttn import parse_ttn

from .vectors import example

CS = example("chirpstack-up-event.json")["body"]
TTS = example("tts-uplink-webhook.json")["body"]
APP = CS["deviceInfo"]["applicationId"]


def test_chirpstack_up() -> None:
    message = parse_mqtt(f"application/{APP}/device/0004a30b001c0530/event/up", json.dumps(CS).encode())
    assert isinstance(message, NetworkUplink)
    assert message.network == "chirpstack" and message.dev_eui == "0004a30b001c0530" and message.f_cnt == 0


def test_chirpstack_other_events_and_topic_case() -> None:
    body = {"time": "2025-12-12T12:00:00Z", "deviceInfo": CS["deviceInfo"], "batteryLevel": 55.0}
    message = parse_mqtt(f"application/{APP}/device/0004A30B001C0530/event/status", json.dumps(body).encode())
    assert isinstance(message, NetworkEvent) and message.event == "status" and message.battery_pct == 55


@pytest.mark.parametrize("suffix", ["up", "join", "down/ack", "down/failed", "service/data"])
@pytest.mark.parametrize("owner", ["site-badges@ttn", "site-badges"])
def test_tts_topics(owner: str, suffix: str) -> None:
    body = dict(TTS)
    if suffix != "up":
        body = {k: v for k, v in TTS.items() if k != "uplink_message"}
        body[{"join": "join_accept", "down/ack": "downlink_ack", "down/failed": "downlink_failed",
              "service/data": "service_data"}[suffix]] = {"correlation_ids": ["x"]}
    message = parse_mqtt(f"v3/{owner}/devices/badge-1c0530/{suffix}", json.dumps(body).encode())
    assert message is not None and message.network == "ttn" and message.dev_eui == "0004a30b001c0530"
    assert isinstance(message, NetworkUplink) == (suffix == "up")
    if isinstance(message, NetworkUplink):
        assert message.f_cnt == 42 and message.downlink is None


@pytest.mark.parametrize("owner", ["site-badges@ttn", "site-badges"])
def test_tts_uplink_carries_its_mqtt_push_topic(owner: str) -> None:
    """Over MQTT there is no X-Downlink-Push: the device's downlink queue is the push topic of
    the same application (and tenant) and device."""
    message = parse_mqtt(f"v3/{owner}/devices/badge-1c0530/up", json.dumps(TTS).encode())
    assert isinstance(message, NetworkUplink)
    assert message.mqtt_push_topic == f"v3/{owner}/devices/badge-1c0530/down/push"
    assert parse_mqtt(f"v3/{owner}/devices/badge-1c0530/down/push", b"{}") is None  # not read back as ours


def test_push_topic_only_for_tts_over_mqtt() -> None:
    assert parse_ttn(TTS, {}).mqtt_push_topic is None  # a webhook: X-Downlink-Push is the route
    message = parse_mqtt(f"application/{APP}/device/0004a30b001c0530/event/up", json.dumps(CS).encode())
    assert isinstance(message, NetworkUplink) and message.mqtt_push_topic is None


#: Every upstream topic of The Things Stack's MQTT server (its topic layout,
#: pkg/applicationserver/io/mqtt/topics) and the ApplicationUp field published on it.
TTS_UPSTREAM_FIELDS = {
    "up/normalized": "uplink_normalized",
    "join": "join_accept",
    "down/ack": "downlink_ack",
    "down/nack": "downlink_nack",
    "down/sent": "downlink_sent",
    "down/failed": "downlink_failed",
    "down/queued": "downlink_queued",
    "down/invalidated": "downlink_queue_invalidated",
    "location/solved": "location_solved",
    "service/data": "service_data",
}


@pytest.mark.parametrize(("suffix", "field"), sorted(TTS_UPSTREAM_FIELDS.items()))
def test_every_tts_upstream_topic(suffix: str, field: str) -> None:
    body = {k: v for k, v in TTS.items() if k != "uplink_message"}
    body[field] = {"f_port": 2}
    message = parse_mqtt(f"v3/site-badges@ttn/devices/badge-1c0530/{suffix}", json.dumps(body).encode())
    assert isinstance(message, NetworkEvent) and message.event == field


@pytest.mark.parametrize(
    "topic",
    [
        "v3/site-badges@ttn/devices/badge-1c0530/down/queue/invalidated",  # not a TTS topic
        f"application/{APP}/device/0004a30b001c0530/command/down",
        "v3/site-badges@ttn/devices/badge-1c0530/down/push",
        "v3/site-badges@ttn/devices/badge-1c0530/down/replace",
        "badgetrack/ci/ping",
        "application/x/device/y/event/up/extra",
        "",
    ],
)
def test_foreign_topics_ignored(topic: str) -> None:
    assert parse_mqtt(topic, b"not even json") is None


@pytest.mark.parametrize(
    ("topic", "payload", "reason"),
    [
        (f"application/{APP}/device/0004a30b001c0530/event/up", b"{not json", "is not JSON"),
        (f"application/{APP}/device/0004a30b001c0530/event/up", b"\xff\xfe", "is not JSON"),
        (f"application/{APP}/device/0004a30b001c0530/event/up", b"[1, 2]", "must be a JSON object"),
        (f"application/{APP}/device/0004a30b001c0530/event/up", b"{}", "deviceInfo missing"),
        (f"application/{APP}/device/00000000000000ff/event/up", json.dumps(CS).encode(), "does not match the topic"),
        ("v3/site-badges@ttn/devices/badge-1c0530/up", b'"up"', "must be a JSON object"),
        ("v3/site-badges@ttn/devices/other-badge/up", json.dumps(TTS).encode(), "does not match the topic"),
        ("v3/site+badges@ttn/devices/badge-1c0530/up", json.dumps(TTS).encode(), "cannot be part of an MQTT topic"),
    ],
)
def test_bad_payloads_on_our_topics(topic: str, payload: bytes, reason: str) -> None:
    with pytest.raises(MessageError) as caught:
        parse_mqtt(topic, payload)
    assert reason in str(caught.value)


def test_subscriptions_cover_topics() -> None:
    assert CHIRPSTACK_SUBSCRIPTION == "application/+/device/+/event/+"
    assert TTS_SUBSCRIPTION.startswith("v3/+/devices/+/")
