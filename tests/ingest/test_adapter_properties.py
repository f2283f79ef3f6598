"""Property tests: no JSON value, and no mutation of a real message, makes an adapter raise
anything but MessageError (the routes answer that with a 4xx; anything else would be a 500)."""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ingest.chirpstack import parse_chirpstack
from ingest.messages import MessageError, NetworkEvent, NetworkUplink
from ingest.mqtt_topics import parse_mqtt
from ingest.ttn import parse_ttn

from .vectors import example

TTS = example("tts-uplink-webhook.json")
CS = example("chirpstack-up-event.json")

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
    | st.sampled_from(["", "0004A30B001C0530", "FWk8", "2025-12-12T12:00:11Z", "0001-01-01T00:00:00+01:00", "²"]),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=12), children, max_size=4),
    max_leaves=12,
)


def _paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key/index path inside a JSON value."""
    found = [prefix] if prefix else []
    if isinstance(value, dict):
        for key, item in value.items():
            found += _paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            found += _paths(item, prefix + (index,))
    return found


def _replace(body: Any, path: tuple, replacement: Any) -> Any:
    body = copy.deepcopy(body)
    target = body
    for step in path[:-1]:
        target = target[step]
    target[path[-1]] = replacement
    return body


TTS_PATHS = _paths(TTS["body"])
CS_PATHS = _paths(CS["body"])


def _accepts_only_message_error(call: Any) -> NetworkUplink | NetworkEvent | None:
    try:
        return call()
    except MessageError as error:
        assert str(error)  # a reason, always
        return None


@given(json_values)
@settings(max_examples=300, deadline=None)
def test_ttn_arbitrary_json(body: Any) -> None:
    _accepts_only_message_error(lambda: parse_ttn(body, {}))


@given(st.sampled_from(TTS_PATHS), json_values)
@settings(max_examples=500, deadline=None)
def test_ttn_mutated_example(path: tuple, replacement: Any) -> None:
    body = _replace(TTS["body"], path, replacement)
    message = _accepts_only_message_error(lambda: parse_ttn(body, TTS["headers"]))
    if isinstance(message, NetworkUplink):
        assert len(message.dev_eui) == 16 and message.dev_eui == message.dev_eui.lower()
        assert message.received_at.utcoffset() is not None and message.received_at.utcoffset().total_seconds() == 0
        json.dumps(message.radio)  # storable as JSON


@given(st.sampled_from(["up", "join", "status", "ack", "txack", "log", "other"]), json_values)
@settings(max_examples=300, deadline=None)
def test_chirpstack_arbitrary_json(event: str, body: Any) -> None:
    _accepts_only_message_error(lambda: parse_chirpstack(event, body))


@given(st.sampled_from(["up", "status"]), st.sampled_from(CS_PATHS), json_values)
@settings(max_examples=500, deadline=None)
def test_chirpstack_mutated_example(event: str, path: tuple, replacement: Any) -> None:
    body = _replace(CS["body"], path, replacement)
    message = _accepts_only_message_error(lambda: parse_chirpstack(event, body))
    if isinstance(message, NetworkUplink):
        json.dumps(message.radio)
    if isinstance(message, NetworkEvent) and message.battery_pct is not None:
        assert 0 <= message.battery_pct <= 100


@given(st.binary(max_size=64) | json_values.map(lambda v: json.dumps(v).encode()))
@settings(max_examples=300, deadline=None)
def test_mqtt_arbitrary_payloads(payload: bytes) -> None:
    for topic in ("application/a/device/0004a30b001c0530/event/up", "v3/app@ttn/devices/badge/up"):
        _accepts_only_message_error(lambda topic=topic: parse_mqtt(topic, payload))


@pytest.mark.parametrize("constant", [b"NaN", b"Infinity", b"-Infinity"])
def test_mqtt_rejects_non_json_constants(constant: bytes) -> None:
    body = json.dumps(CS["body"]).replace('"dr": 3', '"dr": CONST').encode().replace(b"CONST", constant)
    with pytest.raises(MessageError, match="not JSON"):
        parse_mqtt("application/a/device/0004a30b001c0530/event/up", body)


@pytest.mark.parametrize("moment", ["0001-01-01T00:00:00+01:00", "9999-12-31T23:59:59-01:00"])
def test_times_beyond_the_representable_range(moment: str) -> None:
    body = _replace(TTS["body"], ("uplink_message", "received_at"), moment)
    with pytest.raises(MessageError, match="representable range"):
        parse_ttn(body, {})
