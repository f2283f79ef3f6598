"""Downlink request bodies and topics for The Things Stack and ChirpStack."""

from __future__ import annotations

import base64

import pytest

from ingest.codec import Alert, AlertCode, FixNow, decode_downlink, encode_downlink
from ingest.downlink import chirpstack_command_topic_and_body, ttn_mqtt_push_topic, ttn_push_body

PAYLOAD = encode_downlink([FixNow(), Alert(AlertCode.RESTRICTED_ZONE)])


def test_ttn_push_body() -> None:
    body = ttn_push_body(PAYLOAD)
    assert body == {"downlinks": [{"f_port": 2, "frm_payload": "AgQB", "priority": "NORMAL"}]}
    assert decode_downlink(base64.b64decode(body["downlinks"][0]["frm_payload"])) == [FixNow(), Alert(1)]
    confirmed = ttn_push_body(PAYLOAD, 3, priority="HIGH", confirmed=True)["downlinks"][0]
    assert confirmed["f_port"] == 3 and confirmed["priority"] == "HIGH" and confirmed["confirmed"] is True


def test_ttn_mqtt_push_topic() -> None:
    assert ttn_mqtt_push_topic("site-badges", "ttn", "badge-1") == "v3/site-badges@ttn/devices/badge-1/down/push"
    assert ttn_mqtt_push_topic("site-badges", None, "badge-1") == "v3/site-badges/devices/badge-1/down/push"
    with pytest.raises(ValueError):
        ttn_mqtt_push_topic("site/badges", "ttn", "badge-1")


def test_chirpstack_command() -> None:
    topic, body = chirpstack_command_topic_and_body("app-1", "0004A30B001C0530", PAYLOAD)
    assert topic == "application/app-1/device/0004a30b001c0530/command/down"
    assert body == {"devEui": "0004a30b001c0530", "confirmed": False, "fPort": 2, "data": "AgQB"}
    with pytest.raises(ValueError, match="16 hex digits"):
        chirpstack_command_topic_and_body("app-1", "0004a30b", PAYLOAD)
    with pytest.raises(ValueError, match="MQTT topic"):
        chirpstack_command_topic_and_body("app/+", "0004a30b001c0530", PAYLOAD)


@pytest.mark.parametrize(
    ("payload", "f_port", "reason"),
    [(b"", 2, "must not be empty"), (b"\x02" * 243, 2, "exceeds 242"), (b"\x02", 0, "f_port 0"),
     (b"\x02", 224, "f_port 224")],
)
def test_bad_downlinks(payload: bytes, f_port: int, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        ttn_push_body(payload, f_port)
    with pytest.raises(ValueError, match=reason):
        chirpstack_command_topic_and_body("app", "0004a30b001c0530", payload, f_port)
