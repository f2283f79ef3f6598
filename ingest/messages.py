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
