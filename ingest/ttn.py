"""The Things Stack v3 application messages (webhook bodies, MQTT payloads) to network records.

The Things Stack sends one ``ApplicationUp`` per request: an envelope (``end_device_ids``,
``correlation_ids``, ``received_at``) plus exactly one message field (``uplink_message``,
``join_accept``, ``downlink_ack``...). Its JSON omits empty fields: ``f_cnt`` is absent when 0,
``f_port`` when 0 (MAC-only frames), ``frm_payload`` on an empty application payload, and a
webhook field mask can drop more. The adapter therefore requires only what identifies an uplink
and accepts absence of everything else; a field that is present with the wrong type is an error,
because that body did not come from The Things Stack.

A device is identified by its DevEUI (``end_device_ids.dev_eui``). An ABP device may be
registered without one; its messages are identified by application id and device id, which
TTS keeps unique together, through the EUI derived from them
(:func:`ingest.device_identity.derived_dev_eui`, flagged ``dev_eui_derived``). The envelope's
``simulated: true`` (the console's *Simulate uplink*) is carried as the record's ``simulated``.

Radio metadata (``rx_metadata``, ``settings``) are summarised leniently into
:attr:`NetworkUplink.radio`: they are informative, and an odd value there must not lose an
uplink.
"""

from __future__ import annotations

import base64
import logging
import secrets
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import Any, Final

from ingest._json import (
    decode_base64,
    get_int,
    get_object,
    get_str,
    lora_data_rate,
    normalise_dev_eui,
    number_or_none,
    parse_rfc3339,
    reception_time,
)
from ingest.device_identity import derived_dev_eui
from ingest.messages import DownlinkTarget, MessageError, NetworkEvent, NetworkUplink

logger = logging.getLogger(__name__)

UPLINK_EVENT: Final = "uplink_message"

#: Message fields of ``ApplicationUp`` other than the uplink, recorded as events.
EVENT_FIELDS: Final = (
    "join_accept",
    "downlink_ack",
    "downlink_nack",
    "downlink_sent",
    "downlink_failed",
    "downlink_queued",
    "downlink_queue_invalidated",
    "location_solved",
    "service_data",
    "uplink_normalized",
)
_ENVELOPE_FIELDS: Final = frozenset(
    {"end_device_ids", "correlation_ids", "received_at", "simulated", "unique_id"}
)

HEADER_DOWNLINK_PUSH: Final = "x-downlink-push"
HEADER_DOWNLINK_REPLACE: Final = "x-downlink-replace"
HEADER_DOWNLINK_APIKEY: Final = "x-downlink-apikey"


def _header(headers: Mapping[str, str], name: str) -> str | None:
    """Case-insensitive header lookup that works for plain dicts and Starlette's ``Headers``."""
    value = headers.get(name)
    if value is None:
        for key, candidate in headers.items():
            if key.lower() == name:
                value = candidate
                break
    if value is None or not str(value).strip():
        return None
    return str(value).strip()


def downlink_target(headers: Mapping[str, str]) -> DownlinkTarget | None:
    """Where to push downlinks for this device: the webhook's ``X-Downlink-Push`` URL and key.

    ``X-Downlink-Replace`` (replace the queue instead of appending) is not kept:
    :class:`DownlinkTarget` has only the push URL.
    """
    push_url = _header(headers, HEADER_DOWNLINK_PUSH)
    if push_url is None:
        return None
    return DownlinkTarget(push_url=push_url, api_key=_header(headers, HEADER_DOWNLINK_APIKEY))


def _received_at(body: dict[str, Any], message: dict[str, Any] | None, now: datetime | None) -> datetime:
    for container, field in ((message, "uplink_message.received_at"), (body, "received_at")):
        if container is not None and container.get("received_at") is not None:
            return parse_rfc3339(container["received_at"], field)
    logger.debug("TTS message without received_at (field mask?); using the reception time")
    return reception_time(now)


def _radio(message: dict[str, Any]) -> dict[str, Any]:
    """Best RSSI and SNR over the receiving gateways, their count and ids, and the data rate."""
    radio: dict[str, Any] = {}
    metadata = message.get("rx_metadata")
    gateways = [entry for entry in metadata if isinstance(entry, dict)] if isinstance(metadata, list) else []
    if gateways:
        radio["gateway_count"] = len(gateways)
        # rssi is the signal's, channel_rssi the channel's; older stacks send only the latter
        readings = (number_or_none(g.get("rssi", g.get("channel_rssi"))) for g in gateways)
        rssi = [v for v in readings if v is not None]
        snr = [v for v in (number_or_none(g.get("snr")) for g in gateways) if v is not None]
        if rssi:
            radio["rssi_dbm"] = max(rssi)
        if snr:
            radio["snr_db"] = max(snr)
        ids = [
            g["gateway_ids"].get("gateway_id")
            for g in gateways
            if isinstance(g.get("gateway_ids"), dict) and isinstance(g["gateway_ids"].get("gateway_id"), str)
        ]
        if ids:
            radio["gateway_ids"] = ids
    settings = message.get("settings")
    if isinstance(settings, dict):
        data_rate = settings.get("data_rate")
        if isinstance(data_rate, dict):
            radio.update(lora_data_rate(data_rate.get("lora"), "spreading_factor"))
        index = number_or_none(settings.get("data_rate_index"))
        if index is not None:
            radio["data_rate_index"] = int(index)
        frequency = settings.get("frequency")  # a decimal string in TTS JSON (uint64)
        if isinstance(frequency, str) and frequency.isascii() and frequency.isdigit():
            radio["frequency_hz"] = int(frequency)
        elif isinstance(frequency, (int, float)) and number_or_none(frequency) is not None:
            radio["frequency_hz"] = int(frequency)
    return radio


def _message_field(body: dict[str, Any]) -> str:
    if UPLINK_EVENT in body:
        return UPLINK_EVENT
    for name in EVENT_FIELDS:
        if name in body:
            return name
    # A message type newer than this adapter: record it under its own name.
    for name, value in body.items():
        if name not in _ENVELOPE_FIELDS and isinstance(value, dict):
            return name
    raise MessageError(
        "not a The Things Stack application message: no message field "
        "(uplink_message, join_accept, downlink_ack, ...)"
    )


def _device_key(
    ids: dict[str, Any], application_id: str | None, device_id: str | None, *, required: bool
) -> tuple[str | None, bool]:
    """The device's DevEUI, else the EUI derived from its application and device id, and whether
    it is derived; ``(None, False)`` for an event with neither (``required`` False)."""
    if ids.get("dev_eui") is not None:
        return normalise_dev_eui(ids["dev_eui"], "end_device_ids.dev_eui"), False
    if device_id is not None and application_id is not None:
        return derived_dev_eui("ttn", application_id, device_id), True
    if not required:
        return None, False
    needed = "end_device_ids.device_id" if device_id is None else "end_device_ids.application_ids.application_id"
    raise MessageError(
        f"end_device_ids.dev_eui missing: an uplink without it needs {needed} "
        "(a device without DevEUI is identified by application and device id)"
    )


def _simulated(body: dict[str, Any]) -> bool:
    value = body.get("simulated", False)
    if not isinstance(value, bool):
        raise MessageError(f"simulated must be a boolean, not {type(value).__name__}")
    return value


def parse_ttn(
    body: object, headers: Mapping[str, str], *, now: datetime | None = None
) -> NetworkUplink | NetworkEvent:
    """One The Things Stack ``ApplicationUp`` (webhook body or MQTT payload, parsed JSON).

    ``headers`` are the webhook's HTTP headers (``{}`` over MQTT): the downlink push URL and
    API key come from there. ``now`` is used as ``received_at`` when a field mask dropped both
    reception times (default: the current time). Raises :class:`MessageError` with the reason
    when the body is not such a message.
    """
    if not isinstance(body, dict):
        raise MessageError(f"body must be a JSON object, not {type(body).__name__}")
    ids = get_object(body, "end_device_ids", "end_device_ids", required=True)
    assert ids is not None
    device_id = get_str(ids, "device_id", "end_device_ids.device_id")
    application_ids = get_object(ids, "application_ids", "end_device_ids.application_ids", required=False)
    application_id = (
        get_str(application_ids, "application_id", "end_device_ids.application_ids.application_id")
        if application_ids is not None
        else None
    )
    field = _message_field(body)
    message = get_object(body, field, field, required=True)
    assert message is not None
    simulated = _simulated(body)

    if field != UPLINK_EVENT:
        event_eui, event_eui_derived = _device_key(ids, application_id, device_id, required=False)
        return NetworkEvent(
            network="ttn",
            event=field,
            dev_eui=event_eui,
            application_id=application_id,
            received_at=_received_at(body, None, now),
            raw=body,
            dev_eui_derived=event_eui_derived,
            simulated=simulated,
        )

    dev_eui, dev_eui_derived = _device_key(ids, application_id, device_id, required=True)
    assert dev_eui is not None
    frm_payload = message.get("frm_payload")
    payload = b"" if frm_payload is None else decode_base64(frm_payload, "uplink_message.frm_payload")
    return NetworkUplink(
        network="ttn",
        dev_eui=dev_eui,
        application_id=application_id,
        f_cnt=get_int(message, "f_cnt", "uplink_message.f_cnt", low=0, high=2**32 - 1),
        f_port=get_int(message, "f_port", "uplink_message.f_port", low=0, high=255),
        payload=payload,
        received_at=_received_at(body, message, now),
        raw=body,
        device_name=device_id,
        downlink=downlink_target(headers),
        radio=_radio(message),
        dev_eui_derived=dev_eui_derived,
        simulated=simulated,
    )


# --------------------------------------------------------------------------------------------
# Building messages: the inverse of parse_ttn, for the demo fleet, the tests and the benchmarks
# --------------------------------------------------------------------------------------------

EXAMPLE_APPLICATION_ID: Final = "demo-badges"


def _rfc3339(moment: datetime) -> str:
    return moment.astimezone(UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


def ttn_uplink_body(
    *,
    dev_eui: str,
    f_cnt: int,
    payload: bytes,
    received_at: datetime,
    application_id: str = EXAMPLE_APPLICATION_ID,
    device_id: str | None = None,
    f_port: int = 1,
) -> dict[str, Any]:
    """A The Things Stack v3 webhook uplink message as TTS sends it (``f_cnt`` omitted when 0)."""
    stamp = _rfc3339(received_at)
    uplink: dict[str, Any] = {
        "f_port": f_port,
        "frm_payload": base64.b64encode(payload).decode("ascii"),
        "rx_metadata": [
            {
                "gateway_ids": {"gateway_id": "demo-gw-1", "eui": "9C5C8E00001A05C4"},
                "time": stamp,
                "rssi": -92,
                "channel_rssi": -92,
                "snr": 7.5,
                "channel_index": 2,
            }
        ],
        "settings": {
            "data_rate": {"lora": {"bandwidth": 125000, "spreading_factor": 9}},
            "coding_rate": "4/5",
            "frequency": "916800000",
        },
        "received_at": stamp,
        "consumed_airtime": "0.185344s",
    }
    if f_cnt:
        uplink["f_cnt"] = f_cnt
    return {
        "end_device_ids": {
            "device_id": device_id or f"badge-{dev_eui[-6:]}",
            "application_ids": {"application_id": application_id},
            "dev_eui": dev_eui.upper(),
            "join_eui": "70B3D57ED0000000",
        },
        "correlation_ids": [f"as:up:{secrets.token_hex(13).upper()}"],
        "received_at": stamp,
        "uplink_message": uplink,
    }
