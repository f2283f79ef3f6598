"""Request bodies and topics that queue a downlink on the network servers.

- The Things Stack: ``POST`` to the webhook's ``X-Downlink-Push`` URL with
  ``Authorization: Bearer <X-Downlink-Apikey>`` and :func:`ttn_push_body`, or publish the same
  body on :func:`ttn_mqtt_push_topic`.
- ChirpStack v4: publish :func:`chirpstack_command_topic_and_body` over MQTT (the MQTT
  integration's ``command/down`` topic).

Payloads are the fPort-2 bytes of :func:`ingest.codec.encode_downlink`.
"""

from __future__ import annotations

import base64
from typing import Any, Final, Literal

from ingest.codec import DOWNLINK_F_PORT
from ingest.messages import is_dev_eui

#: LoRaWAN application ports are 1..223 (0 is MAC-only, 224 the test port, 225..255 reserved).
_MIN_F_PORT: Final = 1
_MAX_F_PORT: Final = 223
#: The largest LoRaWAN application payload of any data rate (EU868 DR7, US915 DR4...): 242 bytes.
MAX_PAYLOAD_BYTES: Final = 242

TtsPriority = Literal["LOWEST", "LOW", "BELOW_NORMAL", "NORMAL", "ABOVE_NORMAL", "HIGH", "HIGHEST"]


def _check(payload: bytes, f_port: int) -> str:
    if not isinstance(payload, (bytes, bytearray)):
        raise TypeError(f"payload must be bytes, not {type(payload).__name__}")
    if not payload:
        raise ValueError("a downlink payload must not be empty")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"downlink payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    if isinstance(f_port, bool) or not isinstance(f_port, int) or not _MIN_F_PORT <= f_port <= _MAX_F_PORT:
        raise ValueError(f"f_port {f_port!r} out of range ({_MIN_F_PORT}..{_MAX_F_PORT})")
    return base64.b64encode(bytes(payload)).decode("ascii")


def ttn_push_body(
    payload: bytes,
    f_port: int = DOWNLINK_F_PORT,
    *,
    priority: TtsPriority = "NORMAL",
    confirmed: bool = False,
) -> dict[str, Any]:
    """Body for The Things Stack's ``.../down/push`` (HTTP or MQTT): one downlink queued."""
    downlink: dict[str, Any] = {
        "f_port": f_port,
        "frm_payload": _check(payload, f_port),
        "priority": priority,
    }
    if confirmed:
        downlink["confirmed"] = True
    return {"downlinks": [downlink]}


def ttn_mqtt_push_topic(application_id: str, tenant: str | None, device_id: str) -> str:
    """``v3/{application-id}@{tenant-id}/devices/{device-id}/down/push`` (no ``@tenant`` on a
    single-tenant The Things Stack, i.e. when ``tenant`` is ``None`` or empty)."""
    for name, value in (("application_id", application_id), ("device_id", device_id)):
        if not value or "/" in value or "+" in value or "#" in value:
            raise ValueError(f"{name} {value!r} cannot be part of an MQTT topic")
    owner = f"{application_id}@{tenant}" if tenant else application_id
    return f"v3/{owner}/devices/{device_id}/down/push"


def chirpstack_command_topic_and_body(
    application_id: str, dev_eui: str, payload: bytes, f_port: int = DOWNLINK_F_PORT
) -> tuple[str, dict[str, Any]]:
    """Topic ``application/{applicationId}/device/{devEui}/command/down`` and its JSON body
    (``devEui``, ``confirmed``, ``fPort``, base64 ``data``) for ChirpStack v4's MQTT integration."""
    if not application_id or any(c in application_id for c in "/+#"):
        raise ValueError(f"application_id {application_id!r} cannot be part of an MQTT topic")
    if not is_dev_eui(dev_eui):
        raise ValueError(f"dev_eui must be 16 hex digits, got {dev_eui!r}")
    dev_eui = dev_eui.lower()
    body = {"devEui": dev_eui, "confirmed": False, "fPort": f_port, "data": _check(payload, f_port)}
    return f"application/{application_id}/device/{dev_eui}/command/down", body
