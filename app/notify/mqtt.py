"""The MQTT client: where the broker is, how to log in, a paho client configured for it, and a
one-shot publish.

Shared by the MQTT ingest service (a persistent session, manual acknowledgement) and the
downlink sender (one short connection per downlink). paho's network thread reconnects with
exponential backoff (1 s .. 60 s), also when the first connection attempt fails.
"""

from __future__ import annotations

import ssl
import uuid
from dataclasses import dataclass
from urllib.parse import unquote, urlsplit

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion

from app.settings import Settings

_RECONNECT_MIN_DELAY_S = 1
_RECONNECT_MAX_DELAY_S = 60


@dataclass(frozen=True, slots=True)
class MqttOptions:
    """Where the broker is and how to log in."""

    host: str = "127.0.0.1"
    port: int = 1883
    tls: bool = False
    username: str | None = None
    password: str | None = None
    client_id: str = "badgetrack-ingest"
    workers: int = 4
    keepalive_s: int = 30

    @classmethod
    def from_url(
        cls,
        url: str,
        *,
        username: str | None = None,
        password: str | None = None,
        tls: bool = False,
        client_id: str = "badgetrack-ingest",
        workers: int = 4,
    ) -> MqttOptions:
        """``mqtt://[user:pass@]host[:port]`` (1883) or ``mqtts://`` (TLS, 8883)."""
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts", "tcp", "ssl"):
            raise ValueError(f"MQTT URL must start with mqtt:// or mqtts://, got {url!r}")
        use_tls = tls or parts.scheme in ("mqtts", "ssl")
        if not parts.hostname:
            raise ValueError(f"MQTT URL has no host: {url!r}")
        if workers < 1:
            raise ValueError("workers must be at least 1")
        return cls(
            host=parts.hostname,
            port=parts.port or (8883 if use_tls else 1883),
            tls=use_tls,
            username=username or (unquote(parts.username) if parts.username else None),
            password=password or (unquote(parts.password) if parts.password else None),
            client_id=client_id,
            workers=workers,
        )

    @classmethod
    def from_settings(cls, settings: Settings) -> MqttOptions | None:
        """The broker of BADGETRACK_MQTT_URL, or None when none is configured."""
        if not settings.mqtt_url:
            return None
        return cls.from_url(settings.mqtt_url, username=settings.mqtt_username, password=settings.mqtt_password)


def make_client(options: MqttOptions, *, client_id: str, clean_session: bool, manual_ack: bool) -> paho.Client:
    client = paho.Client(
        CallbackAPIVersion.VERSION2,
        client_id=client_id,
        clean_session=clean_session,
        protocol=paho.MQTTv311,
        manual_ack=manual_ack,
    )
    if options.username:
        client.username_pw_set(options.username, options.password)
    if options.tls:
        client.tls_set_context(ssl.create_default_context())
    client.reconnect_delay_set(min_delay=_RECONNECT_MIN_DELAY_S, max_delay=_RECONNECT_MAX_DELAY_S)
    return client


def publish_once(options: MqttOptions, topic: str, payload: bytes, *, qos: int = 1, timeout_s: float = 10.0) -> None:
    """Connect, publish one message, wait for the broker's PUBACK, disconnect.

    Downlinks are rare (a few per badge per day), so a short-lived connection is simpler and
    more robust than sharing the ingest loop's client across processes. Raises ``ConnectionError``
    when the broker cannot be reached or does not acknowledge in time.
    """
    client = make_client(
        options, client_id=f"badgetrack-pub-{uuid.uuid4().hex[:12]}", clean_session=True, manual_ack=False
    )
    try:
        client.connect(options.host, options.port, keepalive=options.keepalive_s)
    except OSError as exc:
        raise ConnectionError(f"MQTT broker {options.host}:{options.port} unreachable: {exc}") from exc
    client.loop_start()
    try:
        info = client.publish(topic, payload, qos=qos)
        info.wait_for_publish(timeout=timeout_s)
        if not info.is_published():
            raise ConnectionError(f"MQTT broker did not acknowledge the publish to {topic} in {timeout_s} s")
    finally:
        client.disconnect()
        client.loop_stop()
