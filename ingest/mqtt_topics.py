"""MQTT topics of the network servers' integrations: which messages are ours, and their parsers.

- ChirpStack v4: ``application/{applicationId}/device/{devEui}/event/{event}``, the same JSON
  bodies as its HTTP integration (:func:`ingest.chirpstack.parse_chirpstack`).
- The Things Stack v3: ``v3/{application-id}[@{tenant-id}]/devices/{device-id}/{message}`` with
  ``{message}`` one of the upstream topics of its MQTT server's topic layout (``up``,
  ``up/normalized``, ``join``, ``down/ack|nack|sent|failed|queued``, ``down/invalidated`` for
  ``downlink_queue_invalidated``, ``location/solved``, ``service/data``), the same
  ``ApplicationUp`` JSON as its webhooks (:func:`ingest.ttn.parse_ttn`). There is no
  ``X-Downlink-Push`` over MQTT: an uplink's ``mqtt_push_topic`` is the device's
  ``v3/{application-id}[@{tenant-id}]/devices/{device-id}/down/push``, owner as in its topic.

Anything else (including the ``command/down`` and ``down/push`` topics the backend itself
publishes to) is not ours and yields ``None``; a bad payload on one of our topics is a
:class:`MessageError`.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from datetime import datetime
from typing import Any, Final

from ingest.chirpstack import parse_chirpstack
from ingest.downlink import ttn_mqtt_push_topic
from ingest.messages import MessageError, NetworkEvent, NetworkUplink
from ingest.ttn import parse_ttn

CHIRPSTACK_TOPIC: Final = re.compile(
    r"application/(?P<application_id>[^/]+)/device/(?P<dev_eui>[^/]+)/event/(?P<event>[^/]+)"
)
TTS_TOPIC: Final = re.compile(
    r"v3/(?P<application_id>[^/@]+)(?:@(?P<tenant_id>[^/]+))?/devices/(?P<device_id>[^/]+)/"
    r"(?P<message>.+)"
)
#: TTS MQTT message suffixes the backend reads: every upstream topic of The Things Stack's MQTT
#: server (``pkg/applicationserver/io/mqtt/topics`` of lorawan-stack).
TTS_UPSTREAM: Final = frozenset(
    {
        "up",
        "up/normalized",
        "join",
        "down/queued",
        "down/sent",
        "down/ack",
        "down/nack",
        "down/failed",
        "down/invalidated",
        "service/data",
        "location/solved",
    }
)

#: Subscription filters for the MQTT ingest service.
CHIRPSTACK_SUBSCRIPTION: Final = "application/+/device/+/event/+"
TTS_SUBSCRIPTION: Final = "v3/+/devices/+/#"


def _reject_constant(name: str) -> None:
    """NaN and Infinity are not JSON (RFC 8259), though Python's reader accepts them."""
    raise ValueError(f"{name} is not a JSON value")


def _json_object(payload: bytes, topic: str) -> dict[str, Any]:
    try:
        body = json.loads(payload, parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as error:
        raise MessageError(f"payload on {topic} is not JSON: {error}") from None
    if not isinstance(body, dict):
        raise MessageError(f"payload on {topic} must be a JSON object, not {type(body).__name__}")
    return body


def parse_mqtt(
    topic: str, payload: bytes, *, now: datetime | None = None
) -> NetworkUplink | NetworkEvent | None:
    """Parse one MQTT message; ``None`` when the topic is not a network-server event topic."""
    match = CHIRPSTACK_TOPIC.fullmatch(topic)
    if match is not None:
        body = _json_object(payload, topic)
        message = parse_chirpstack(match["event"], body, now=now)
        if message.dev_eui is not None and message.dev_eui != match["dev_eui"].lower():
            raise MessageError(
                f"deviceInfo.devEui {message.dev_eui} does not match the topic's {match['dev_eui']}"
            )
        return message
    match = TTS_TOPIC.fullmatch(topic)
    if match is not None and match["message"] in TTS_UPSTREAM:
        body = _json_object(payload, topic)
        message = parse_ttn(body, {}, now=now)
        ids = body.get("end_device_ids", {})
        if ids.get("device_id") is not None and ids["device_id"] != match["device_id"]:
            raise MessageError(
                f"end_device_ids.device_id {ids['device_id']!r} does not match the topic's "
                f"{match['device_id']!r}"
            )
        if isinstance(message, NetworkUplink):
            try:
                push_topic = ttn_mqtt_push_topic(match["application_id"], match["tenant_id"], match["device_id"])
            except ValueError as error:  # a wildcard character: no broker delivers such a topic
                raise MessageError(f"topic {topic!r}: {error}") from None
            return replace(message, mqtt_push_topic=push_topic)
        return message
    return None


def shared_subscription(topic_filter: str, group: str | None) -> str:
    """``topic_filter`` as a member of the shared subscription ``group`` (``$share/<group>/...``,
    MQTT v5 and Mosquitto/EMQX for v3.1.1 clients too): the broker hands each message to one of
    the group's subscribers instead of to all of them. ``None`` or ``""``: the filter unchanged."""
    if not group:
        return topic_filter
    if any(ch in group for ch in "/+#") or group.startswith("$"):
        raise ValueError(f"shared subscription group {group!r}: no '/', '+', '#' or leading '$'")
    return f"$share/{group}/{topic_filter}"
