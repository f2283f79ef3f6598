"""The Things Stack v3 webhook bodies: the shared example, omitted fields, other messages, bad bodies."""

from __future__ import annotations

import base64
import copy
import re
from datetime import UTC, datetime
from typing import Any

import pytest

from ingest.codec import decode_uplink
from ingest.device_identity import derived_dev_eui
from ingest.messages import DownlinkTarget, MessageError, NetworkEvent, NetworkUplink
from ingest.ttn import parse_ttn

from .vectors import example

EXAMPLE = example("tts-uplink-webhook.json")


def _body() -> dict[str, Any]:
    return copy.deepcopy(EXAMPLE["body"])


def test_shared_example() -> None:
    message = parse_ttn(_body(), EXAMPLE["headers"])
    assert isinstance(message, NetworkUplink)
    assert message.network == "ttn"
    assert message.dev_eui == "0004a30b001c0530"
    assert message.application_id == "site-badges"
    assert message.device_name == "badge-1c0530"
    assert message.f_cnt == 42 and message.f_port == 1
    assert message.payload == base64.b64decode(EXAMPLE["body"]["uplink_message"]["frm_payload"])
    assert message.received_at == datetime(2025, 12, 12, 12, 0, 11, 200000, tzinfo=UTC)
    assert message.raw == EXAMPLE["body"]
    assert message.downlink == DownlinkTarget(
        push_url=EXAMPLE["headers"]["X-Downlink-Push"], api_key=EXAMPLE["headers"]["X-Downlink-Apikey"]
    )
    assert message.radio["rssi_dbm"] == -97 and message.radio["snr_db"] == 7.25
    assert message.radio["gateway_count"] == 1 and message.radio["data_rate"] == "SF9BW125"
    assert message.radio["frequency_hz"] == 916800000
    uplink = decode_uplink(message.payload)  # the example carries segments, a fix and a status
    assert len(uplink.segments) == 2 and uplink.fix is not None and uplink.status is not None


def test_headers_case_insensitive_and_optional() -> None:
    headers = {"x-downlink-push": "https://tts.example/push", "X-DOWNLINK-APIKEY": "NNSXS.KEY"}
    message = parse_ttn(_body(), headers)
    assert message.downlink == DownlinkTarget("https://tts.example/push", "NNSXS.KEY")
    assert parse_ttn(_body(), {}).downlink is None
    assert parse_ttn(_body(), {"X-Downlink-Push": "https://tts.example/push"}).downlink == DownlinkTarget(
        "https://tts.example/push", None
    )


def test_omitted_fields() -> None:
    body = _body()
    message_fields = body["uplink_message"]
    for key in ("f_cnt", "frm_payload", "rx_metadata", "settings", "received_at"):
        del message_fields[key]
    body["end_device_ids"]["dev_eui"] = "0004a30b001c0530"
    message = parse_ttn(body, {})
    assert isinstance(message, NetworkUplink)
    assert message.f_cnt is None  # TTS omits f_cnt == 0
    assert message.payload == b""
    assert message.radio == {}
    assert message.received_at == datetime(2025, 12, 12, 12, 0, 11, 200000, tzinfo=UTC)  # top-level
    del body["received_at"]
    fallback = datetime(2030, 1, 1, tzinfo=UTC)
    assert parse_ttn(body, {}, now=fallback).received_at == fallback
    del body["end_device_ids"]["application_ids"]
    assert parse_ttn(body, {}).application_id is None


def test_mac_only_frame_has_no_port() -> None:
    body = _body()
    del body["uplink_message"]["f_port"], body["uplink_message"]["frm_payload"]
    message = parse_ttn(body, {})
    assert message.f_port is None and message.payload == b""


def test_extra_fields_ignored_and_best_radio() -> None:
    body = _body()
    body["brand_new_field"] = {"x": 1}
    body["uplink_message"]["decoded_payload"] = {"anything": True}
    body["uplink_message"]["rx_metadata"].append(
        {"gateway_ids": {"gateway_id": "gw-2"}, "rssi": -80, "snr": -2.5}
    )
    body["uplink_message"]["rx_metadata"].append({"gateway_ids": {"gateway_id": "gw-3"}, "snr": 9})
    message = parse_ttn(body, {})
    assert isinstance(message, NetworkUplink)
    assert message.radio["rssi_dbm"] == -80 and message.radio["snr_db"] == 9
    assert message.radio["gateway_count"] == 3
    assert message.radio["gateway_ids"] == ["gw-quay-3", "gw-2", "gw-3"]


def test_simulated_uplink_flagged() -> None:
    body = _body()
    assert parse_ttn(body, {}).simulated is False
    body["simulated"] = True  # the console's "Simulate uplink": no radio carried it
    message = parse_ttn(body, {})
    assert isinstance(message, NetworkUplink) and message.simulated is True
    assert message.payload == base64.b64decode(EXAMPLE["body"]["uplink_message"]["frm_payload"])
    assert message.raw["simulated"] is True
    body["simulated"] = False
    assert parse_ttn(body, {}).simulated is False


def test_simulated_event_flagged() -> None:
    body = _body()
    del body["uplink_message"]
    body["downlink_queued"] = {"f_port": 2, "frm_payload": "AQDw"}
    body["simulated"] = True
    message = parse_ttn(body, {})
    assert isinstance(message, NetworkEvent) and message.simulated is True


def _abp_body(application_id: str = "site-badges", device_id: str = "badge-abp-7") -> dict[str, Any]:
    """An uplink of an ABP device registered without a DevEUI: TTS sends no end_device_ids.dev_eui."""
    body = _body()
    del body["end_device_ids"]["dev_eui"], body["end_device_ids"]["join_eui"]
    body["end_device_ids"]["device_id"] = device_id
    body["end_device_ids"]["application_ids"]["application_id"] = application_id
    return body


def test_abp_uplink_without_dev_eui_is_keyed_by_application_and_device_id() -> None:
    message = parse_ttn(_abp_body(), {})
    assert isinstance(message, NetworkUplink)
    assert message.dev_eui_derived is True
    assert message.dev_eui == derived_dev_eui("ttn", "site-badges", "badge-abp-7")
    assert re.fullmatch(r"[0-9a-f]{16}", message.dev_eui)
    first_octet = int(message.dev_eui[:2], 16)
    assert first_octet & 0x02 and not first_octet & 0x01  # locally administered, unicast
    assert message.application_id == "site-badges" and message.device_name == "badge-abp-7"
    assert message.payload == base64.b64decode(EXAMPLE["body"]["uplink_message"]["frm_payload"])
    assert message.raw == _abp_body()
    assert parse_ttn(_body(), {}).dev_eui_derived is False


def test_derived_dev_eui_is_stable_and_distinct() -> None:
    key = parse_ttn(_abp_body(), {}).dev_eui
    assert parse_ttn(_abp_body(), {}).dev_eui == key  # the same device, message after message
    others = {
        parse_ttn(_abp_body(device_id="badge-abp-8"), {}).dev_eui,
        parse_ttn(_abp_body(application_id="other-site"), {}).dev_eui,
        parse_ttn(_abp_body(application_id="site-badges-badge", device_id="abp-7"), {}).dev_eui,
    }
    assert key not in others and len(others) == 3
    # a derived key is never the (globally administered) DevEUI of a real device
    assert key != EXAMPLE["body"]["end_device_ids"]["dev_eui"].lower()


def test_abp_event_without_dev_eui_gets_the_same_key() -> None:
    body = _abp_body()
    del body["uplink_message"]
    body["downlink_failed"] = {"error": {"name": "no_device_session"}}
    message = parse_ttn(body, {})
    assert isinstance(message, NetworkEvent) and message.dev_eui_derived is True
    assert message.dev_eui == parse_ttn(_abp_body(), {}).dev_eui


def test_nanosecond_and_offset_times() -> None:
    body = _body()
    body["uplink_message"]["received_at"] = "2025-12-12T13:00:11.123456789+01:00"
    assert parse_ttn(body, {}).received_at == datetime(2025, 12, 12, 12, 0, 11, 123456, tzinfo=UTC)
    body["uplink_message"]["received_at"] = "2025-12-12T12:00:11Z"
    assert parse_ttn(body, {}).received_at == datetime(2025, 12, 12, 12, 0, 11, tzinfo=UTC)


@pytest.mark.parametrize(
    "field",
    [
        "join_accept",
        "downlink_ack",
        "downlink_nack",
        "downlink_sent",
        "downlink_failed",
        "downlink_queued",
        "location_solved",
        "service_data",
        "uplink_normalized",
        "some_future_message",
    ],
)
def test_other_messages_are_events(field: str) -> None:
    body = _body()
    del body["uplink_message"]
    body[field] = {"session_key_id": "AXA50tHUGUucuzS/bCGMNw==", "received_at": "2025-12-12T12:00:00Z"}
    message = parse_ttn(body, {})
    assert isinstance(message, NetworkEvent)
    assert message.event == field and message.network == "ttn"
    assert message.dev_eui == "0004a30b001c0530" and message.application_id == "site-badges"
    assert message.received_at == datetime(2025, 12, 12, 12, 0, 11, 200000, tzinfo=UTC)


def test_event_without_any_device_identity() -> None:
    body = _body()
    del body["uplink_message"], body["end_device_ids"]["dev_eui"], body["end_device_ids"]["device_id"]
    body["downlink_queued"] = {"f_port": 2, "frm_payload": "AQDw"}
    message = parse_ttn(body, {})
    assert isinstance(message, NetworkEvent) and message.dev_eui is None and not message.dev_eui_derived


def _mutated(change: Any) -> object:
    body = _body()
    result = change(body)
    return body if result is None else result


@pytest.mark.parametrize(
    ("make_body", "reason"),
    [
        (lambda b: [b], "body must be a JSON object, not list"),
        (lambda b: "uplink", "body must be a JSON object, not str"),
        (lambda b: 42, "body must be a JSON object, not int"),
        (lambda b: b.pop("end_device_ids") and b, "end_device_ids missing"),
        (lambda b: b.update(end_device_ids="x"), "end_device_ids must be an object"),
        (
            lambda b: b["end_device_ids"].pop("dev_eui") and b["end_device_ids"].pop("device_id") and b,
            "end_device_ids.dev_eui missing: an uplink without it needs end_device_ids.device_id",
        ),
        (
            lambda b: b["end_device_ids"].pop("dev_eui") and b["end_device_ids"].pop("application_ids") and b,
            "needs end_device_ids.application_ids.application_id",
        ),
        (lambda b: b.update(simulated="yes"), "simulated must be a boolean"),
        (lambda b: b["end_device_ids"].update(dev_eui="0004A30B001C05"), "16 hex digits"),
        (lambda b: b["end_device_ids"].update(dev_eui="0004A30B001C05ZZ"), "16 hex digits"),
        (lambda b: b["end_device_ids"].update(dev_eui=1234), "must be a string"),
        (lambda b: b["end_device_ids"].update(device_id=7), "end_device_ids.device_id must be a string"),
        (lambda b: b["end_device_ids"].update(application_ids=["a"]), "application_ids must be an object"),
        (lambda b: b.pop("uplink_message") and b, "no message field"),
        (lambda b: b.update(uplink_message="FWk8"), "uplink_message must be an object"),
        (lambda b: b["uplink_message"].update(frm_payload="not base64!"), "frm_payload is not valid base64"),
        (lambda b: b["uplink_message"].update(frm_payload="FWk8A"), "frm_payload is not valid base64"),
        (lambda b: b["uplink_message"].update(frm_payload=[1, 2]), "frm_payload must be a base64 string"),
        (lambda b: b["uplink_message"].update(f_cnt="forty-two"), "f_cnt must be an integer"),
        (lambda b: b["uplink_message"].update(f_cnt=4.2), "f_cnt must be an integer"),
        (lambda b: b["uplink_message"].update(f_cnt=True), "f_cnt must be an integer"),
        (lambda b: b["uplink_message"].update(f_cnt=-1), "f_cnt -1 out of range"),
        (lambda b: b["uplink_message"].update(f_port=256), "f_port 256 out of range"),
        (lambda b: b["uplink_message"].update(received_at="yesterday"), "not an RFC 3339 timestamp"),
        (lambda b: b["uplink_message"].update(received_at="2025-12-12T12:00:11"), "not an RFC 3339"),
        (lambda b: b["uplink_message"].update(received_at="2025-13-12T12:00:11Z"), "not a valid time"),
        (lambda b: b["uplink_message"].update(received_at=1765540800), "must be an RFC 3339 string"),
    ],
)
def test_bad_bodies(make_body: Any, reason: str) -> None:
    with pytest.raises(MessageError) as caught:
        parse_ttn(_mutated(make_body), EXAMPLE["headers"])
    assert reason in str(caught.value)


@pytest.mark.parametrize("received_at", ["0001-01-01T00:00:00Z", "1999-12-31T23:59:59Z", "9999-12-31T23:59:59Z"])
def test_implausible_reception_times_are_refused(received_at: str) -> None:
    body = _body()
    body["received_at"] = received_at
    body["uplink_message"]["received_at"] = received_at
    with pytest.raises(MessageError, match="not a plausible network-server time"):
        parse_ttn(body, {})
