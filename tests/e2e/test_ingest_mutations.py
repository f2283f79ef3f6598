"""Real-shaped webhook bodies with one field replaced by arbitrary JSON: never a 5xx.

Schemathesis only knows the bodies are "objects"; these mutations reach deep into the adapters
and the pipeline (wrong types, huge numbers, odd strings and times in every field of a real
TTS or ChirpStack message) through the live server.
"""

from __future__ import annotations

import copy
import os
import secrets
import time
from datetime import UTC, datetime
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusion.uplink import Segment, Uplink
from ingest.chirpstack import chirpstack_up_body
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import Server

EXAMPLES = int(os.environ.get("BADGETRACK_FUZZ_EXAMPLES", "60"))

_json = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=30)
    | st.sampled_from(["", "0" * 16, "9999-12-31T23:59:59Z", "0001-01-01T00:00:00Z", "AAAA", "x" * 300]),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=6,
)


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    paths = [prefix] if prefix else []
    if isinstance(value, dict):
        for key, item in value.items():
            paths += _paths(item, (*prefix, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            paths += _paths(item, (*prefix, index))
    return paths


def _replace(body: dict[str, Any], path: tuple[Any, ...], new: Any) -> dict[str, Any]:
    mutated = copy.deepcopy(body)
    target: Any = mutated
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = new
    return mutated


def _template(kind: str) -> dict[str, Any]:
    payload = encode_uplink(Uplink(t0=int(time.time()) - 60, segments=(Segment(5, 3.0, 6.0, 1.0),)))
    builder = ttn_uplink_body if kind == "ttn" else chirpstack_up_body
    return builder(dev_eui=secrets.token_hex(8), f_cnt=5, payload=payload, received_at=datetime.now(UTC))


def test_mutated_real_messages_never_get_a_server_error(server: Server) -> None:
    templates = {kind: _template(kind) for kind in ("ttn", "chirpstack")}
    paths = {kind: _paths(body) for kind, body in templates.items()}
    client = server.ingest()
    seen: dict[int, int] = {}

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=not os.environ.get("BADGETRACK_FUZZ_RANDOM"),
              database=None, suppress_health_check=list(HealthCheck))
    @given(kind=st.sampled_from(["ttn", "chirpstack"]), data=st.data())
    def check(kind: str, data: st.DataObject) -> None:
        path = data.draw(st.sampled_from(paths[kind]))
        body = _replace(templates[kind], path, data.draw(_json))
        url = "/api/v1/ingest/ttn" if kind == "ttn" else "/api/v1/ingest/chirpstack?event=up"
        response = client.post(url, json=body)
        seen[response.status_code] = seen.get(response.status_code, 0) + 1
        assert response.status_code < 500, (kind, path, body, response.text)
        if response.status_code >= 400:
            assert response.json()["detail"]

    with client:
        check()
    assert seen.get(200, 0) > 0 and sum(v for k, v in seen.items() if 400 <= k < 500) > 0, seen
