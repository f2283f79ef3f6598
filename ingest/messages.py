"""What a network server told us, independent of which server it was.

The adapters (``ingest.ttn``, ``ingest.chirpstack``) turn each server's JSON into these records;
the pipeline in ``app`` stores them raw and feeds the decoded payload to the filter.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Final, Literal

Network = Literal["ttn", "chirpstack"]

# A DevEUI as the network servers and the API give it: 16 hex digits, either case (stored lower-case).
DEV_EUI_PATTERN: Final = r"^[0-9A-Fa-f]{16}$"
_DEV_EUI: Final = re.compile(DEV_EUI_PATTERN)


def is_dev_eui(value: object) -> bool:
    """Whether ``value`` is a DevEUI: a string of 16 hex digits, either case."""
    return isinstance(value, str) and _DEV_EUI.fullmatch(value) is not None


class MessageError(ValueError):
    """The body is not a valid message of that network server (answered with a 4xx)."""


@dataclass(frozen=True, slots=True)
class DownlinkTarget:
    """How to reach the badge back: The Things Stack's per-webhook push URL and its API key."""

    push_url: str
    api_key: str | None = None


@dataclass(frozen=True, slots=True)
class NetworkUplink:
    """One uplink. ``dev_eui`` is the key the backend knows the device by: its DevEUI, or for a
    device the network server sent without one (a TTS ABP device), the EUI derived from its
    application and device id (:func:`ingest.device_identity.derived_dev_eui`,
    ``dev_eui_derived``). ``simulated``: the network server says no radio carried it (TTS's
    console *Simulate uplink*), so it must not be taken for the wearer's state."""

    network: Network
    dev_eui: str  # 16 lower-case hex digits
    application_id: str | None
    f_cnt: int | None  # None when the server omitted it (TTS omits 0) -> treated as 0
    f_port: int | None  # None for MAC-only frames
    payload: bytes
    received_at: datetime  # network server's reception time, UTC, timezone-aware
    raw: dict[str, Any]  # the message body exactly as received
    device_name: str | None = None
    downlink: DownlinkTarget | None = None
    radio: dict[str, Any] = field(default_factory=dict)  # best rssi/snr, data rate, gateway count
    dev_eui_derived: bool = False  # True: no DevEUI from the network server, dev_eui is derived
    simulated: bool = False
    mqtt_push_topic: str | None = None  # TTS over MQTT: the topic that queues this device's downlinks


@dataclass(frozen=True, slots=True)
class NetworkEvent:
    """Any other event (join, status, ack, txack, log, downlink_*): recorded, mostly ignored."""

    network: Network
    event: str  # e.g. "join", "status", "ack", "txack", "log", "join_accept", "downlink_failed"
    dev_eui: str | None
    application_id: str | None
    received_at: datetime
    raw: dict[str, Any]
    battery_pct: int | None = None  # ChirpStack status events
    dev_eui_derived: bool = False  # as for NetworkUplink
    simulated: bool = False
