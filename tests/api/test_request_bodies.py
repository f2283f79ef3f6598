"""Request bodies (app/api/body_guard.py): authenticated before they are read, capped (413,
declared or chunked), and strict JSON on every route (NaN/Infinity, lone surrogates, NUL: a 4xx
that does not echo the value, and no log line that prints it). Real server on loopback; raw
sockets where the test must control what is sent and when."""

from __future__ import annotations

import json
import logging
import socket
from collections.abc import Iterable, Iterator
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from app.common.strict_json import JsonRefused, loads_strict
from tests.api.conftest import Deployment

HUGE = 100 * 1024 * 1024  # what the attacker declared


def _raw_request(base_url: str, head: str, body_parts: Iterable[bytes] = (), *, timeout_s: float = 10.0) -> int:
    """Send the request head, then body parts only while no response has arrived; return the
    status. A server that answers before any body byte was sent did not read the body."""
    url = urlsplit(base_url)
    with socket.create_connection((url.hostname, url.port), timeout=timeout_s) as sock:
        sock.sendall(head.encode("latin-1"))
        sock.setblocking(False)
        response = b""
        for part in body_parts:
            try:
                response += sock.recv(65536)
            except BlockingIOError:
                pass
            if response:
                break
            try:
                sock.sendall(part)
            except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                break
        sock.setblocking(True)
        sock.settimeout(timeout_s)
        while b"\r\n" not in response:
            chunk = sock.recv(65536)
            if not chunk:
                break
            response += chunk
    return int(response.split(b" ", 2)[1])


def _head(method: str, path: str, *, token: str | None = None, length: int | None = None,
          content_type: str = "application/json") -> str:
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", f"Content-Type: {content_type}"]
    if token:
        lines.append(f"Authorization: Bearer {token}")
    lines.append(f"Content-Length: {length}" if length is not None else "Transfer-Encoding: chunked")
    return "\r\n".join(lines) + "\r\n\r\n"


def _chunks(total: int, size: int = 64 * 1024) -> Iterator[bytes]:
    sent = 0
    while sent < total:
        yield f"{size:x}\r\n".encode() + b" " * size + b"\r\n"
        sent += size
    yield b"0\r\n\r\n"


# ----------------------------------------------------------------------------- authentication first


@pytest.mark.parametrize("path", ["/api/v1/facilities", "/api/v1/keys", "/api/v1/geofences", "/api/v1/ingest/ttn"])
def test_an_unauthenticated_large_body_is_refused_unread(api: Deployment, path: str) -> None:
    for token in (None, "bt_deadbeef_" + "0" * 43, api.tokens["revoked"]):
        # Declared 100 MB, not one byte sent: the answer comes anyway.
        assert _raw_request(api.base_url, _head("POST", path, token=token, length=HUGE)) == 401
        # Chunked: the first 64 KiB chunk is all the server gets before it answers.
        assert _raw_request(api.base_url, _head("POST", path, token=token), _chunks(HUGE)) == 401


def test_an_oversize_body_is_413_declared_or_chunked_on_every_kind_of_route(api: Deployment) -> None:
    settings = api.settings
    cases = [
        ("POST", "/api/v1/facilities", api.tokens["operator"], settings.max_body_bytes, "application/json"),
        ("POST", "/api/v1/geofences", api.tokens["admin_a"], settings.max_body_bytes, "application/json"),
        ("PUT", f"/api/v1/badges/{api.badges['a'][0]}", api.tokens["admin_a"], settings.max_body_bytes, "text/plain"),
        ("POST", "/api/v1/ingest/ttn", api.tokens["ingest_a"], settings.max_ingest_body_bytes, "application/json"),
    ]
    for method, path, token, limit, content_type in cases:
        declared = _raw_request(api.base_url, _head(method, path, token=token, length=HUGE, content_type=content_type))
        assert declared == 413, (path, declared)
        chunked = _raw_request(api.base_url, _head(method, path, token=token, content_type=content_type),
                               _chunks(limit + 128 * 1024))
        assert chunked == 413, (path, "chunked", chunked)
    # Just under the cap is read and judged on its content (here: not a facility).
    with api.client("operator") as client:
        padded = b'{"name": "' + b"x" * (settings.max_body_bytes - 64) + b'"}'
        response = client.post("/api/v1/facilities", content=padded, headers={"Content-Type": "application/json"})
        assert response.status_code == 422 and "200 characters" in response.text


def test_early_authentication_keeps_each_routes_roles(api: Deployment) -> None:
    """The principal authenticated before the body is handed to the route's own role check: a
    role that may not do this still gets 403, one that may still succeeds."""
    with api.client("manager_a") as client:
        assert client.post("/api/v1/keys", json={"role": "manager", "name": "x"}).status_code == 403
    with api.client("admin_a") as client:
        assert client.put(f"/api/v1/badges/{api.badges['a'][0]}", json={"display_name": "once"}).status_code == 200


# ----------------------------------------------------------------------------- strict JSON


def _explicit_cases(api: Deployment) -> list[tuple[str, str, str, str]]:
    a_badge = api.badges["a"][0]
    ring = '[[NaN, -23.5614], [-46.6550, -23.5614], [-46.6550, -23.5620], [-46.6559, -23.5620], [NaN, -23.5614]]'
    return [
        ("admin_a", "POST", "/api/v1/geofences",
         '{"name": "nan zone", "kind": "restricted", "geometry": {"type": "Polygon", "coordinates": [' + ring + ']}}'),
        ("operator", "POST", "/api/v1/keys",
         f'{{"role": "manager", "name": "k\\ud800", "facility_id": {api.facility_a}}}'),
        ("admin_a", "PUT", f"/api/v1/badges/{a_badge}", '{"wearer": "\\ud800 Silva"}'),
        ("admin_a", "PUT", f"/api/v1/badges/{a_badge}", '{"display_name": "lone \\udfff low"}'),
        ("admin_a", "POST", f"/api/v1/badges/{a_badge}/downlink",
         '{"commands": [{"cmd": "gnss_interval", "seconds": Infinity}]}'),
        ("operator", "POST", "/api/v1/facilities", '{"name": "nan site", "origin": {"lat": NaN, "lon": 0}}'),
        ("operator", "POST", "/api/v1/facilities", '{"name": "inf site", "accuracy_target_m": Infinity}'),
        ("operator", "PUT", f"/api/v1/facilities/{api.facility_b}", '{"accuracy_target_m": NaN}'),
        ("operator", "PUT", f"/api/v1/facilities/{api.facility_b}", '{"origin": {"lat": -Infinity, "lon": 1}}'),
        ("admin_a", "POST", "/api/v1/subscriptions",
         '{"url": "https://hooks.example.com/x", "secret": "0123456789abcdef\\ud800"}'),
        ("admin_a", "POST", "/api/v1/subscriptions",
         '{"url": "https://hooks.example.com/\\udbff", "secret": "0123456789abcdef0123"}'),
        ("operator", "POST", f"/api/v1/facilities/{api.facility_b}/evacuate", '{"badges": ["\\ud800"]}'),
    ]


def _assert_clean_4xx(response: httpx.Response, label: object) -> None:
    assert 400 <= response.status_code < 500, (label, response.status_code, response.text[:300])
    try:
        loads_strict(response.content)  # the answer itself is strict JSON: nothing unprintable echoed
    except JsonRefused as error:
        raise AssertionError((label, str(error), response.text[:300])) from None
    assert response.json()["detail"], label


def test_nan_infinity_and_lone_surrogates_are_4xx_with_a_reason(
    api: Deployment, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    for who, method, path, text in _explicit_cases(api):
        with api.client(who) as client:
            response = client.request(method, path, content=text.encode(), headers={"Content-Type": "application/json"})
        _assert_clean_4xx(response, (method, path, text[:60]))
        assert response.status_code == 422 and response.json()["detail"][0]["type"] == "json_invalid", response.text
    _assert_nothing_unprintable_logged(caplog)


def _body_properties(document: dict[str, Any], operation: dict[str, Any]) -> list[str]:
    schema = operation["requestBody"]["content"]["application/json"]["schema"]
    for option in schema.get("anyOf", [schema]):
        if "$ref" in option:
            schema = document["components"]["schemas"][option["$ref"].rsplit("/", 1)[1]]
            break
    return sorted(schema.get("properties", {})) or ["field"]


BAD_VALUES = ["NaN", "Infinity", "-Infinity", '"\\ud800"', '"x\\udfffy"', '["\\udbff"]', '{"k": NaN}',
              '{"\\ud800": 1}', '"nul\\u0000"']


def test_every_json_route_of_the_openapi_document_refuses_unprintable_values(
    api: Deployment, caplog: pytest.LogCaptureFixture
) -> None:
    """Each top-level field of every JSON body in /openapi.json, with every bad value: a 4xx whose
    answer is strict JSON. Path parameters point at real objects, so a value that got through
    would reach the database."""
    caplog.set_level(logging.INFO)
    document = httpx.get(f"{api.base_url}/openapi.json").json()
    parameters = {"dev_eui": api.badges["a"][0], "facility_id": str(api.facility_b),
                  "geofence_id": str(api.geofences["a"]), "subscription_id": "1"}
    swept = 0
    for path, item in document["paths"].items():
        for method, operation in item.items():
            if "application/json" not in operation.get("requestBody", {}).get("content", {}):
                continue
            url = path.format(**{name: parameters[name] for name in parameters if "{" + name + "}" in path})
            who = "ingest_a" if "/ingest/" in path else "operator"
            query = {"event": "up"} if path.endswith("/chirpstack") else None
            with api.client(who) as client:
                for field in _body_properties(document, operation):
                    for bad in BAD_VALUES:
                        text = json.dumps({field: "placeholder"}).replace('"placeholder"', bad)
                        response = client.request(method.upper(), url, params=query, content=text.encode(),
                                                  headers={"Content-Type": "application/json"})
                        _assert_clean_4xx(response, (method, path, text))
                        swept += 1
    assert swept >= 12 * len(BAD_VALUES)
    _assert_nothing_unprintable_logged(caplog)


def _assert_nothing_unprintable_logged(caplog: pytest.LogCaptureFixture) -> None:
    errors = [record for record in caplog.records if record.levelno >= logging.ERROR]
    assert errors == [], [record.getMessage()[:200] for record in errors]
    for record in caplog.records:
        text = record.getMessage() + " ".join(str(value) for value in vars(record).values())
        assert not any(0xD800 <= ord(char) <= 0xDFFF or char == "\x00" for char in text), record.getMessage()[:200]
