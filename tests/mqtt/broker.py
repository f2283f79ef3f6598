"""The real MQTT broker the MQTT tests talk to, and a recording subscriber.

``TEST_MQTT_URL`` (CI sets it; default ``mqtt://127.0.0.1:1883``). When the broker cannot be
reached the tests are skipped, except under CI (``CI`` set), where that is a failure: the MQTT
path is part of "done" and must not silently stop being tested.
"""

from __future__ import annotations

import os
import queue
import socket
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from app.notify.mqtt import MqttOptions


def broker_url() -> str:
    return os.environ.get("TEST_MQTT_URL", "mqtt://127.0.0.1:1883")


def broker_options(**overrides: object) -> MqttOptions:
    """Options for the test broker; skips (or fails under CI) when it is unreachable."""
    options = MqttOptions.from_url(broker_url())
    try:
        with socket.create_connection((options.host, options.port), timeout=2.0):
            pass
    except OSError as exc:
        message = f"MQTT broker {options.host}:{options.port} unreachable: {exc}"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    if overrides:
        fields = {name: getattr(options, name) for name in options.__dataclass_fields__}
        fields.update(overrides)
        options = MqttOptions(**fields)  # type: ignore[arg-type]
    return options


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:12]}"


@contextmanager
def subscriber(options: MqttOptions, topic: str, timeout_s: float = 10.0) -> Iterator[queue.Queue[paho.MQTTMessage]]:
    """Subscribe to ``topic`` (QoS 1) and yield a queue receiving every message on it."""
    received: queue.Queue[paho.MQTTMessage] = queue.Queue()
    subscribed = queue.Queue[bool]()
    client = paho.Client(CallbackAPIVersion.VERSION2, client_id=unique("bt-test-sub"), clean_session=True)
    client.on_message = lambda _c, _u, message: received.put(message)
    client.on_subscribe = lambda *_args: subscribed.put(True)
    client.on_connect = lambda c, *_args: c.subscribe(topic, qos=1)
    client.connect(options.host, options.port)
    client.loop_start()
    try:
        subscribed.get(timeout=timeout_s)
        yield received
    finally:
        client.disconnect()
        client.loop_stop()


def publish(options: MqttOptions, messages: list[tuple[str, bytes]], timeout_s: float = 10.0) -> None:
    """Publish ``(topic, payload)`` pairs in order at QoS 1 from one connection (like a network server)."""
    client = paho.Client(CallbackAPIVersion.VERSION2, client_id=unique("bt-test-pub"), clean_session=True)
    client.max_inflight_messages_set(100)
    client.connect(options.host, options.port)
    client.loop_start()
    try:
        infos = [client.publish(topic, payload, qos=1) for topic, payload in messages]
        for info in infos:
            info.wait_for_publish(timeout=timeout_s)
            assert info.is_published()
    finally:
        client.disconnect()
        client.loop_stop()


def forget_session(options: MqttOptions) -> None:
    """Drop the broker's persistent session of ``options.client_id`` (tests use fresh ids)."""
    client = paho.Client(CallbackAPIVersion.VERSION2, client_id=options.client_id, clean_session=True)
    client.connect(options.host, options.port)
    client.loop_start()
    try:
        time.sleep(0.05)
    finally:
        client.disconnect()
        client.loop_stop()
