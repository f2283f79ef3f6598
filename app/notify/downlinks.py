"""Sending a downlink (fPort 2 commands) back to a badge through its network server.

* The Things Stack: each webhook delivery carries ``X-Downlink-Push`` (a per-device URL of the
  webhook's downlink queue) and ``X-Downlink-Apikey``; the pipeline keeps both on the badge row.
  We POST ``{"downlinks": [{"f_port", "frm_payload", "priority"}]}`` there with the key as bearer,
  only to a URL the push policy follows (:mod:`app.notify.push_policy`), through the guarded
  transport of the webhooks (addresses checked at connection time, no redirects, no proxies).
  A refusal is reported by its status code only: the body of a foreign server is never echoed.
  A badge heard only through The Things Stack's MQTT server has no push URL; its uplinks' topic
  names its queue instead (``v3/{app}[@{tenant}]/devices/{dev}/down/push``, kept on the badge
  row), and the same body is published there on the broker of ``BADGETRACK_MQTT_URL``.
* ChirpStack v4: the MQTT integration takes commands on
  ``application/{applicationId}/device/{devEui}/command/down``; we publish the JSON there (QoS 1,
  waiting for the broker's acknowledgement).

What gets sent is a decision of the caller (an admin through the API, later the alert engine);
this module only knows how to reach the badge and says clearly when it cannot.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from app.notify.mqtt import MqttOptions, publish_once
from app.notify.push_policy import PushPolicy, RefusedPushUrl
from app.notify.webhooks.urlpolicy import RefusedAddress, guarded_client
from ingest.codec import DOWNLINK_F_PORT
from ingest.downlink import chirpstack_command_topic_and_body, ttn_push_body

log = logging.getLogger(__name__)


class DownlinkError(Exception):
    """A downlink could not be sent; ``str()`` says why, in words fit for an API answer."""


class NoDownlinkRoute(DownlinkError):
    """We do not know how to reach this badge (no push URL yet, no broker configured, ...)."""


class DownlinkDeliveryError(DownlinkError):
    """The network server or broker refused the downlink or could not be reached."""


@dataclass(frozen=True, slots=True)
class DownlinkRoute:
    """How to reach one badge, as the last uplinks told us."""

    dev_eui: str
    network: str | None  # "ttn" | "chirpstack" | None (never heard from)
    application_id: str | None
    push_url: str | None = None  # The Things Stack X-Downlink-Push
    api_key: str | None = None  # The Things Stack X-Downlink-Apikey
    mqtt_topic: str | None = None  # The Things Stack over MQTT: the device's down/push topic

    @classmethod
    def from_badge(cls, badge: Any) -> DownlinkRoute:
        """From an ``app.db.models.Badge`` row."""
        return cls(
            dev_eui=badge.dev_eui,
            network=badge.network,
            application_id=badge.application_id,
            push_url=badge.downlink_push_url,
            api_key=badge.downlink_api_key,
            mqtt_topic=badge.downlink_mqtt_topic,
        )


@dataclass(frozen=True, slots=True)
class DownlinkResult:
    dev_eui: str
    network: str
    f_port: int
    payload_hex: str
    destination: str  # push URL without query string, or the MQTT topic


def _redacted(url: str) -> str:
    parts = urlsplit(url)
    return urlunsplit((parts.scheme, parts.hostname or "", parts.path, "", ""))


class DownlinkSender:
    """Sends downlinks; one instance per process (it keeps an HTTP connection pool).

    ``mqtt`` is the broker ChirpStack and The Things Stack's MQTT server listen on (None:
    ChirpStack badges, and TTS badges known only over MQTT, cannot be reached).
    ``push_policy`` says which TTS push URLs are followed (the default: public addresses only, any host).
    """

    def __init__(
        self,
        *,
        mqtt: MqttOptions | None = None,
        push_policy: PushPolicy | None = None,
        timeout_s: float = 10.0,
    ) -> None:
        self._mqtt = mqtt
        self._timeout_s = timeout_s
        self._push_policy = push_policy or PushPolicy()
        self._http = guarded_client(self._push_policy.addresses, timeout_s)
        self._http.headers["User-Agent"] = "badgetrack-downlink/1"

    def close(self) -> None:
        self._http.close()

    def send(
        self, route: DownlinkRoute, payload: bytes, *, f_port: int = DOWNLINK_F_PORT,
        context: Mapping[str, Any] | None = None,
    ) -> DownlinkResult:
        """Queue ``payload`` on the badge's network server; logged once, with ``context`` (why it
        was sent) among the fields."""
        if not payload:
            raise DownlinkError("empty downlink payload")
        if route.network == "ttn":
            result = self._send_ttn(route, payload, f_port)
        elif route.network == "chirpstack":
            result = self._send_chirpstack(route, payload, f_port)
        else:
            raise NoDownlinkRoute(f"badge {route.dev_eui} has not uplinked through a known network server yet")
        log.info(
            "downlink sent",
            extra={
                **(context or {}),
                "dev_eui": route.dev_eui,
                "network": result.network,
                "f_port": f_port,
                "payload_hex": result.payload_hex,
                "destination": result.destination,
            },
        )
        return result

    def _send_ttn(self, route: DownlinkRoute, payload: bytes, f_port: int) -> DownlinkResult:
        if not route.push_url and route.mqtt_topic:
            self._publish(route.mqtt_topic, json.dumps(ttn_push_body(payload, f_port=f_port)).encode(),
                          "The Things Stack")
            return DownlinkResult(route.dev_eui, "ttn", f_port, payload.hex(), route.mqtt_topic)
        if not route.push_url:
            raise NoDownlinkRoute(
                f"badge {route.dev_eui}: no X-Downlink-Push URL or MQTT push topic received yet "
                "(enable downlinks on the The Things Stack webhook, or ingest its MQTT server)"
            )
        try:
            # Stored under an earlier policy, perhaps: checked again (addresses: at connection time).
            self._push_policy.check_shape(route.push_url)
        except RefusedPushUrl as exc:
            raise NoDownlinkRoute(f"badge {route.dev_eui}: stored {exc}") from None
        headers = {"Content-Type": "application/json"}
        if route.api_key:
            headers["Authorization"] = f"Bearer {route.api_key}"
        body = ttn_push_body(payload, f_port=f_port)
        destination = _redacted(route.push_url)
        try:
            response = self._http.post(route.push_url, content=json.dumps(body), headers=headers)
        except RefusedAddress as exc:
            raise NoDownlinkRoute(f"badge {route.dev_eui}: stored push URL refused: {exc}") from None
        except httpx.HTTPError as exc:
            raise DownlinkDeliveryError(f"The Things Stack unreachable at {destination}: {type(exc).__name__}") from exc
        if not response.is_success:
            # Only the status: the body is another server's, and not ours to relay.
            raise DownlinkDeliveryError(f"The Things Stack refused the downlink: HTTP {response.status_code}")
        return DownlinkResult(route.dev_eui, "ttn", f_port, payload.hex(), destination)

    def _send_chirpstack(self, route: DownlinkRoute, payload: bytes, f_port: int) -> DownlinkResult:
        if not route.application_id:
            raise NoDownlinkRoute(f"badge {route.dev_eui}: ChirpStack application id unknown")
        topic, body = chirpstack_command_topic_and_body(route.application_id, route.dev_eui, payload, f_port=f_port)
        self._publish(topic, json.dumps(body).encode(), "ChirpStack")
        return DownlinkResult(route.dev_eui, "chirpstack", f_port, payload.hex(), topic)

    def _publish(self, topic: str, data: bytes, network_name: str) -> None:
        """Publish on the broker of ``mqtt`` (QoS 1, waiting for its acknowledgement)."""
        if self._mqtt is None:
            raise NoDownlinkRoute(f"no MQTT broker configured for {network_name} downlinks (BADGETRACK_MQTT_URL)")
        try:
            publish_once(self._mqtt, topic, data, timeout_s=self._timeout_s)
        except (ConnectionError, OSError) as exc:
            raise DownlinkDeliveryError(f"{network_name} downlink not published: {exc}") from exc
