"""ChirpStack v4 integration events (HTTP integration with JSON encoding, MQTT) to network records.

ChirpStack posts every event to the same URL with ``?event=up|join|status|ack|txack|log|
location|integration`` and a protobuf-JSON body in camelCase: ``deviceInfo`` (``devEui``
lower-case, ``applicationId``, ``deviceName``), for ``up`` also ``fCnt`` (sent even when 0),
``fPort``, base64 ``data`` (absent on an empty payload), ``time`` and ``rxInfo``/``txInfo`` (zero
values omitted). The MQTT integration publishes the same bodies on
``application/{applicationId}/device/{devEui}/event/{event}``.

``time`` (the gateway/network-server reception time) is set on ``up`` events by ChirpStack;
when it is absent (e.g. no gateway time and an older ChirpStack), the caller's reception time
``now`` is used instead (default: the current time): the badge's own clock in the payload, not
``received_at``, orders the track, so a reception-time fallback cannot corrupt it.
"""

from __future__ import annotations

import base64
import logging
import math
import secrets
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
from ingest.messages import MessageError, NetworkEvent, NetworkUplink

logger = logging.getLogger(__name__)

UP: Final = "up"
#: Events ChirpStack v4 documents besides ``up``; others are recorded under their own name.
KNOWN_EVENTS: Final = frozenset({"join", "status", "ack", "txack", "log", "location", "integration"})


def _received_at(body: dict[str, Any], now: datetime | None) -> datetime:
    if body.get("time") is not None:
        return parse_rfc3339(body["time"], "time")
    return reception_time(now)


def _radio(body: dict[str, Any]) -> dict[str, Any]:
    """Best RSSI and SNR over ``rxInfo``, gateway count and ids, data rate from ``dr``/``txInfo``."""
    radio: dict[str, Any] = {}
    rx_info = body.get("rxInfo")
    gateways = [entry for entry in rx_info if isinstance(entry, dict)] if isinstance(rx_info, list) else []
    if gateways:
        radio["gateway_count"] = len(gateways)
        # protobuf JSON omits zero values: a missing rssi/snr is 0, not unknown.
        rssi = [number_or_none(g.get("rssi", 0)) for g in gateways]
        snr = [number_or_none(g.get("snr", 0)) for g in gateways]
        if any(v is not None for v in rssi):
            radio["rssi_dbm"] = max(v for v in rssi if v is not None)
        if any(v is not None for v in snr):
            radio["snr_db"] = max(v for v in snr if v is not None)
        ids = [g["gatewayId"] for g in gateways if isinstance(g.get("gatewayId"), str)]
        if ids:
            radio["gateway_ids"] = ids
    data_rate_index = number_or_none(body.get("dr", 0))
    if data_rate_index is not None:
        radio["data_rate_index"] = int(data_rate_index)
    tx_info = body.get("txInfo")
    if isinstance(tx_info, dict):
        frequency = number_or_none(tx_info.get("frequency"))
        if frequency is not None:
            radio["frequency_hz"] = int(frequency)
        modulation = tx_info.get("modulation")
        if isinstance(modulation, dict):
            radio.update(lora_data_rate(modulation.get("lora"), "spreadingFactor"))
    return radio


def _battery_pct(body: dict[str, Any]) -> int | None:
    """``status`` event battery: ``round(batteryLevel)`` %, or ``None`` when the event has none.

    ChirpStack v4 fills its ``StatusEvent`` from the device's DevStatusAns battery byte:
    0 sets ``externalPowerSource``, 255 sets ``batteryLevelUnavailable``, and 1..254 give
    ``batteryLevel`` = byte / 254 * 100, i.e. 0.39..100 (``chirpstack/src/maccommand/dev_status.rs``).
    ``batteryLevel`` stays 0.0 in the first two cases, and protobuf JSON omits zero values and
    false flags. A level that is absent or 0 is therefore never a reading, with or without the
    flags: it means unknown, never an empty battery (which would raise a low-battery alert).
    """
    if body.get("externalPowerSource") is True or body.get("batteryLevelUnavailable") is True:
        return None
    level = body.get("batteryLevel")
    if level is None:
        return None
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level):
        raise MessageError(f"batteryLevel must be a number, not {type(level).__name__}")
    if not 0 <= level <= 100:
        raise MessageError(f"batteryLevel {level} out of range (0..100)")
    return None if level == 0 else round(level)


def parse_chirpstack(
    event: str, body: object, *, now: datetime | None = None
) -> NetworkUplink | NetworkEvent:
    """One ChirpStack v4 event (``event`` from ``?event=`` or the MQTT topic, ``body`` parsed
    JSON). Raises :class:`MessageError` with the reason when it is not a valid event body;
    unknown event names are recorded as :class:`NetworkEvent`, not rejected."""
    if not isinstance(event, str) or not event.strip():
        raise MessageError("event missing: ChirpStack passes it as ?event=up|join|status|...")
    event = event.strip().lower()
    if not isinstance(body, dict):
        raise MessageError(f"body must be a JSON object, not {type(body).__name__}")
    known = event == UP or event in KNOWN_EVENTS
    device_info = get_object(body, "deviceInfo", "deviceInfo", required=known)
    dev_eui: str | None = None
    application_id: str | None = None
    device_name: str | None = None
    if device_info is not None:
        raw_eui = device_info.get("devEui")
        if raw_eui is None and known:
            raise MessageError("deviceInfo.devEui missing")
        dev_eui = None if raw_eui is None else normalise_dev_eui(raw_eui, "deviceInfo.devEui")
        application_id = get_str(device_info, "applicationId", "deviceInfo.applicationId")
        device_name = get_str(device_info, "deviceName", "deviceInfo.deviceName")

    if event != UP:
        if event not in KNOWN_EVENTS:
            logger.info("ChirpStack event unknown to this adapter: recorded", extra={"event": event})
        return NetworkEvent(
            network="chirpstack",
            event=event,
            dev_eui=dev_eui,
            application_id=application_id,
            received_at=_received_at(body, now),
            raw=body,
            battery_pct=_battery_pct(body) if event == "status" else None,
        )

    assert dev_eui is not None
    data = body.get("data")
    return NetworkUplink(
        network="chirpstack",
        dev_eui=dev_eui,
        application_id=application_id,
        f_cnt=get_int(body, "fCnt", "fCnt", low=0, high=2**32 - 1),
        f_port=get_int(body, "fPort", "fPort", low=0, high=255),
        payload=b"" if data is None else decode_base64(data, "data"),
        received_at=_received_at(body, now),
        raw=body,
        device_name=device_name,
        radio=_radio(body),
    )


# --------------------------------------------------------------------------------------------
# Building messages: the inverse of parse_chirpstack, for the tests and the benchmarks
# --------------------------------------------------------------------------------------------


def chirpstack_up_body(
    *,
    dev_eui: str,
    f_cnt: int,
    payload: bytes,
    received_at: datetime,
    application_id: str = "17c82e96-be03-4f38-aef3-f83d48582d97",
    device_name: str | None = None,
    f_port: int = 1,
) -> dict[str, Any]:
    """A ChirpStack v4 ``up`` event, JSON encoding (``fCnt: 0`` explicit, zero values omitted)."""
    return {
        "deduplicationId": f"{secrets.token_hex(4)}-4401-4b8d-9386-{secrets.token_hex(6)}",
        "time": received_at.astimezone(UTC).isoformat(timespec="microseconds"),
        "deviceInfo": {
            "tenantId": "52f14cd4-c6f1-4fbd-8f87-4025e1d49242",
            "tenantName": "Demo",
            "applicationId": application_id,
            "applicationName": "badges",
            "deviceProfileName": "smart-badge",
            "deviceName": device_name or f"badge {dev_eui[-4:]}",
            "devEui": dev_eui.lower(),
            "tags": {},
        },
        "devAddr": "00189440",
        "adr": True,
        "dr": 3,
        "fCnt": f_cnt,
        "fPort": f_port,
        "confirmed": False,
        "data": base64.b64encode(payload).decode("ascii"),
        "rxInfo": [{"gatewayId": "0016c001f153a14c", "rssi": -96, "snr": 8.5, "context": "E3OWOQ=="}],
        "txInfo": {
            "frequency": 916800000,
            "modulation": {"lora": {"bandwidth": 125000, "spreadingFactor": 9, "codeRate": "CR_4_5"}},
        },
    }
