"""ChirpStack v4 HTTP integration events (JSON encoding): the shared example, every event, bad bodies."""

from __future__ import annotations

import base64
import copy
from datetime import UTC, datetime
from typing import Any

import pytest

from ingest.chirpstack import parse_chirpstack
from ingest.codec import decode_uplink
from ingest.messages import MessageError, NetworkEvent, NetworkUplink

from .vectors import example

EXAMPLE = example("chirpstack-up-event.json")
DEVICE_INFO = EXAMPLE["body"]["deviceInfo"]


def _body() -> dict[str, Any]:
    return copy.deepcopy(EXAMPLE["body"])


def test_shared_example() -> None:
    message = parse_chirpstack("up", _body())
    assert isinstance(message, NetworkUplink)
    assert message.network == "chirpstack"
    assert message.dev_eui == "0004a30b001c0530"
    assert message.application_id == "17c82e96-be03-4f38-aef3-f83d48582d97"
    assert message.device_name == "badge 0530"
    assert message.f_cnt == 0 and message.f_port == 1
    assert message.payload == base64.b64decode(EXAMPLE["body"]["data"])
    assert message.received_at == datetime(2025, 12, 12, 12, 0, 11, 187521, tzinfo=UTC)
    assert message.downlink is None and message.raw == EXAMPLE["body"]
    assert message.radio["rssi_dbm"] == -96 and message.radio["snr_db"] == 8.5
    assert message.radio["data_rate_index"] == 3 and message.radio["data_rate"] == "SF9BW125"
    assert message.radio["frequency_hz"] == 916800000 and message.radio["gateway_count"] == 1
    assert decode_uplink(message.payload).fix is not None


def test_upper_case_dev_eui_and_event_name() -> None:
    body = _body()
    body["deviceInfo"]["devEui"] = "0004A30B001C0530"
    assert parse_chirpstack(" UP ", body).dev_eui == "0004a30b001c0530"


def test_omitted_fields() -> None:
    body = _body()
    for key in ("data", "fCnt", "time", "rxInfo", "txInfo", "dr"):
        del body[key]
    del body["deviceInfo"]["applicationId"]
    fallback = datetime(2030, 1, 1, tzinfo=UTC)
    message = parse_chirpstack("up", body, now=fallback)
    assert isinstance(message, NetworkUplink)
    assert message.payload == b"" and message.f_cnt is None and message.application_id is None
    assert message.received_at == fallback
    assert message.radio == {"data_rate_index": 0}  # protobuf JSON omits dr == 0


def test_zero_values_omitted_in_rx_info() -> None:
    body = _body()
    body["rxInfo"] = [{"gatewayId": "a", "rssi": -110}, {"gatewayId": "b", "snr": -3.0}]
    radio = parse_chirpstack("up", body).radio
    assert radio["rssi_dbm"] == 0  # gateway b's rssi is omitted, i.e. 0 dBm in protobuf JSON terms
    assert radio["snr_db"] == 0 and radio["gateway_ids"] == ["a", "b"]


def _event_body(**fields: Any) -> dict[str, Any]:
    return {"deduplicationId": "x", "time": "2025-12-12T12:05:00.5+00:00", "deviceInfo": dict(DEVICE_INFO), **fields}


@pytest.mark.parametrize(
    ("event", "fields"),
    [
        ("join", {"devAddr": "00189440"}),
        ("ack", {"queueItemId": "q", "acknowledged": True, "fCntDown": 7}),
        ("txack", {"downlinkId": 1, "fCntDown": 7, "gatewayId": "0016c001f153a14c"}),
        ("log", {"level": "ERROR", "code": "UPLINK_CODEC", "description": "boom"}),
        ("location", {"location": {"latitude": -27.6, "longitude": -48.5}}),
        ("integration", {"integrationName": "loracloud", "eventType": "geolocation"}),
        ("status", {"margin": 10, "batteryLevel": 87.4}),
        ("mystery", {"whatever": 1}),
    ],
)
def test_every_event_type(event: str, fields: dict[str, Any]) -> None:
    message = parse_chirpstack(event, _event_body(**fields))
    assert isinstance(message, NetworkEvent)
    assert message.event == event and message.network == "chirpstack"
    assert message.dev_eui == "0004a30b001c0530"
    assert message.application_id == DEVICE_INFO["applicationId"]
    assert message.received_at == datetime(2025, 12, 12, 12, 5, 0, 500000, tzinfo=UTC)
    assert message.battery_pct == (87 if event == "status" else None)


@pytest.mark.parametrize(
    ("fields", "battery_pct"),
    [
        ({"batteryLevel": 100.0}, 100),
        ({"batteryLevel": 0.39370078}, 0),  # DevStatusAns battery 1 of 254: a real, empty battery
        ({"margin": 5}, None),  # batteryLevel omitted: ChirpStack had no level to report
        ({"batteryLevel": 0}, None),  # the protobuf default, written out by an encoder that emits defaults
        ({"batteryLevelUnavailable": True}, None),
        ({"externalPowerSource": True, "batteryLevel": 0}, None),
        ({"externalPowerSource": True}, None),
    ],
)
def test_status_battery(fields: dict[str, Any], battery_pct: int | None) -> None:
    message = parse_chirpstack("status", _event_body(**fields))
    assert isinstance(message, NetworkEvent) and message.battery_pct == battery_pct


def test_status_with_every_zero_value_omitted_is_unknown_battery() -> None:
    """ChirpStack v4 writes protobuf JSON without zero values: a status event of a device that
    answered DevStatusAns with margin 0 and no battery level carries no status field at all."""
    message = parse_chirpstack("status", _event_body())
    assert isinstance(message, NetworkEvent) and message.event == "status"
    assert message.battery_pct is None


def test_unknown_event_without_device_info_is_recorded() -> None:
    message = parse_chirpstack("brand-new", {"time": "2025-12-12T12:00:00Z"})
    assert isinstance(message, NetworkEvent) and message.dev_eui is None


def _mutated(change: Any) -> object:
    body = _body()
    result = change(body)
    return body if result is None else result


@pytest.mark.parametrize(
    ("make_body", "reason"),
    [
        (lambda b: [b], "body must be a JSON object, not list"),
        (lambda b: "up", "body must be a JSON object, not str"),
        (lambda b: b.pop("deviceInfo") and b, "deviceInfo missing"),
        (lambda b: b.update(deviceInfo=[1]), "deviceInfo must be an object"),
        (lambda b: b["deviceInfo"].pop("devEui") and b, "deviceInfo.devEui missing"),
        (lambda b: b["deviceInfo"].update(devEui="00-04-a3"), "16 hex digits"),
        (lambda b: b["deviceInfo"].update(applicationId=17), "applicationId must be a string"),
        (lambda b: b.update(data="%%%"), "data is not valid base64"),
        (lambda b: b.update(data=[21, 105]), "data must be a base64 string"),
        (lambda b: b.update(fCnt="0x10"), "fCnt must be an integer"),
        (lambda b: b.update(fCnt=2**32), "fCnt 4294967296 out of range"),
        (lambda b: b.update(fPort=1.5), "fPort must be an integer"),
        (lambda b: b.update(time="12:00"), "not an RFC 3339 timestamp"),
    ],
)
def test_bad_up_bodies(make_body: Any, reason: str) -> None:
    with pytest.raises(MessageError) as caught:
        parse_chirpstack("up", _mutated(make_body))
    assert reason in str(caught.value)


@pytest.mark.parametrize(
    ("event", "body", "reason"),
    [
        ("", {}, "event missing"),
        ("status", _event_body(batteryLevel="full"), "batteryLevel must be a number"),
        ("status", _event_body(batteryLevel=140.0), "batteryLevel 140.0 out of range"),
        ("join", {"time": "2025-12-12T12:00:00Z"}, "deviceInfo missing"),
        ("log", _event_body(time=5), "time must be an RFC 3339 string"),
    ],
)
def test_bad_event_bodies(event: str, body: object, reason: str) -> None:
    with pytest.raises(MessageError) as caught:
        parse_chirpstack(event, body)
    assert reason in str(caught.value)
