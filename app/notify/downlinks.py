"""Sending a downlink (fPort 2 commands) back to a badge through its network server.

* The Things Stack: each webhook delivery carries ``X-Downlink-Push`` (a per-device URL of the
  webhook's downlink queue) and ``X-Downlink-Apikey``; the pipeline keeps both on the badge row.
  We POST ``{"downlinks": [{"f_port", "frm_payload", "priority"}]}`` there with the key as bearer.
* ChirpStack v4: the MQTT integration takes commands on
  ``application/{applicationId}/device/{devEui}/command/down``; we publish the JSON there (QoS 1,
  waiting for the broker's acknowledgement).

What gets sent is a decision of the caller (an admin through the API, later the alert engine);
this module only knows how to reach the badge and says clearly when it cannot.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from app.notify.mqtt import MqttOptions, publish_once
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

    @classmethod
    def from_badge(cls, badge: Any) -> DownlinkRoute:
        """From an ``app.db.models.Badge`` row."""
        return cls(
            dev_eui=badge.dev_eui,
            network=badge.network,
            application_id=badge.application_id,
            push_url=badge.downlink_push_url,
            api_key=badge.downlink_api_key,
        )


@dataclass(frozen=True, slots=True)
class DownlinkResult:
    dev_eui: str
    network: str
    f_port: int
    payload_hex: str
    destination: str  # push URL without query string, or the MQTT topic


# The Things Stack's webhook downlink queue: /api/v3/as/applications/{app}/webhooks/{id}/devices/{dev}/down/push
_TTS_PUSH_PATH = re.compile(r"/api/v3/as/applications/[^/]+/webhooks/[^/]+/devices/[^/]+/down/(push|replace)")


def _redacted(url: str) -> str:
    parts = urlsplit(url)
    return urlunsplit((parts.scheme, parts.hostname or "", parts.path, "", ""))


class DownlinkSender:
    """Sends downlinks; one instance per process (it keeps an HTTP connection pool).

    ``mqtt`` is the broker ChirpStack listens on (None: ChirpStack badges cannot be reached).
    """

    def __init__(
        self,
        *,
        mqtt: MqttOptions | None = None,
        timeout_s: float = 10.0,
    ) -> None:
        self._mqtt = mqtt
        self._timeout_s = timeout_s
        self._http = httpx.Client(
            timeout=timeout_s, headers={"User-Agent": "badgetrack-downlink/1"}, follow_redirects=False
        )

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
        if not route.push_url:
            raise NoDownlinkRoute(
                f"badge {route.dev_eui}: no X-Downlink-Push URL received yet "
                "(enable downlinks on the The Things Stack webhook)"
            )
        parts = urlsplit(route.push_url)
        if parts.scheme not in ("http", "https"):
            raise NoDownlinkRoute(f"badge {route.dev_eui}: stored push URL is not http(s)")
        if not _TTS_PUSH_PATH.fullmatch(parts.path):
            # The URL comes from a webhook header: only ever POST to a TTS push endpoint, so an
            # ingest key cannot turn the server into a client of arbitrary internal URLs.
            raise NoDownlinkRoute(f"badge {route.dev_eui}: stored push URL is not a The Things Stack push endpoint")
        headers = {"Content-Type": "application/json"}
        if route.api_key:
            headers["Authorization"] = f"Bearer {route.api_key}"
        body = ttn_push_body(payload, f_port=f_port)
        destination = _redacted(route.push_url)
        try:
            response = self._http.post(route.push_url, content=json.dumps(body), headers=headers)
        except httpx.HTTPError as exc:
            raise DownlinkDeliveryError(f"The Things Stack unreachable at {destination}: {exc}") from exc
        if not response.is_success:
            raise DownlinkDeliveryError(
                f"The Things Stack refused the downlink: HTTP {response.status_code} {response.text[:200]}"
            )
        return DownlinkResult(route.dev_eui, "ttn", f_port, payload.hex(), destination)

    def _send_chirpstack(self, route: DownlinkRoute, payload: bytes, f_port: int) -> DownlinkResult:
        if not route.application_id:
            raise NoDownlinkRoute(f"badge {route.dev_eui}: ChirpStack application id unknown")
        if self._mqtt is None:
            raise NoDownlinkRoute("no MQTT broker configured for ChirpStack downlinks (BADGETRACK_MQTT_URL)")
        topic, body = chirpstack_command_topic_and_body(route.application_id, route.dev_eui, payload, f_port=f_port)
        data = json.dumps(body).encode()
        try:
            publish_once(self._mqtt, topic, data, timeout_s=self._timeout_s)
        except (ConnectionError, OSError) as exc:
            raise DownlinkDeliveryError(f"ChirpStack downlink not published: {exc}") from exc
        return DownlinkResult(route.dev_eui, "chirpstack", f_port, payload.hex(), topic)
