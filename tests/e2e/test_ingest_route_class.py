"""The webhooks' route class (app/receive/fast_route.py) over real HTTP: no dependency solving
per request, and the same answers as FastAPI's own handler for the same endpoints."""

from __future__ import annotations

import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any

import fastapi.routing
import httpx
import pytest

from app.receive import routes
from fusion.uplink import Segment, Uplink
from ingest.chirpstack import chirpstack_up_body
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import Server

TTN = "/api/v1/ingest/ttn"
CHIRPSTACK = "/api/v1/ingest/chirpstack"
# The same endpoint functions on FastAPI's plain APIRoute (its dependency solver, its response
# serialisation), added to the running app beside the real routes.
PLAIN_TTN = "/plain/ingest/ttn"
PLAIN_CHIRPSTACK = "/plain/ingest/chirpstack"


def _payload() -> bytes:
    return encode_uplink(Uplink(t0=int(time.time()) - 60, segments=(Segment(12, 6.3, 7.25, 3.5),)))


def _ttn(dev_eui: str) -> dict[str, Any]:
    return ttn_uplink_body(dev_eui=dev_eui, f_cnt=1, payload=_payload(), received_at=datetime.now(UTC))


@contextmanager
def _solver_calls(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """The paths whose requests went through FastAPI's ``solve_dependencies`` (an observing
    wrapper around FastAPI's own function)."""
    calls: list[str] = []
    original = fastapi.routing.solve_dependencies

    async def observed(*args: Any, **kwargs: Any) -> Any:
        calls.append(kwargs["request"].url.path)
        return await original(*args, **kwargs)

    monkeypatch.setattr(fastapi.routing, "solve_dependencies", observed)
    yield calls


def test_the_webhooks_are_answered_without_solving_dependencies(server: Server,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    eui = secrets.token_hex(8)
    with _solver_calls(monkeypatch) as calls, server.ingest() as client:
        assert client.post(TTN, json=_ttn(eui)).status_code == 200
        body = chirpstack_up_body(dev_eui=secrets.token_hex(8), f_cnt=1, payload=_payload(),
                                  received_at=datetime.now(UTC))
        assert client.post(CHIRPSTACK, params={"event": "up"}, json=body).status_code == 200
        assert client.post(TTN, content=b"[1]", headers={"Content-Type": "application/json"}).status_code == 400
        with server.client(None) as anonymous:
            assert anonymous.post(TTN, json=_ttn(eui)).status_code == 401
        assert calls == []
        # The observer sees the other routes (a route of FastAPI's own class).
        with server.client(server.admin_token) as admin:
            assert admin.get("/api/v1/badges").status_code == 200
        assert calls == ["/api/v1/badges"]


def _answer(response: httpx.Response) -> tuple[int, bytes, dict[str, str]]:
    headers = {name: response.headers[name] for name in ("content-type", "content-length", "www-authenticate",
                                                          "retry-after") if name in response.headers}
    return response.status_code, response.content, headers


def test_the_answers_equal_fastapis_own_handler(server: Server) -> None:
    app = server.app
    app.add_api_route(PLAIN_TTN, routes.ingest_ttn, methods=["POST"], response_model=routes.IngestResult)
    app.add_api_route(PLAIN_CHIRPSTACK, routes.ingest_chirpstack, methods=["POST"],
                      response_model=routes.IngestResult)
    assert not isinstance(app.router.routes[-1], routes.IngestRoute)
    eui = secrets.token_hex(8)
    stored = _ttn(eui)
    up = chirpstack_up_body(dev_eui=secrets.token_hex(8), f_cnt=1, payload=_payload(), received_at=datetime.now(UTC))
    with server.ingest() as client:
        assert client.post(TTN, json=stored).json()["status"] == "processed"
        assert client.post(CHIRPSTACK, params={"event": "up"}, json=up).json()["status"] == "processed"
    json_headers = {"Content-Type": "application/json"}
    cases: list[tuple[str | None, str, dict[str, Any]]] = [
        # (token: ingest / admin / none / a wrong one, route, request)
        ("ingest", "ttn", {"json": stored}),  # a repeat: duplicate, the same uplink id
        ("ingest", "chirpstack", {"params": {"event": "up"}, "json": up}),
        ("ingest", "chirpstack", {"params": [("event", "bogus event"), ("event", "up")], "json": up}),
        ("ingest", "chirpstack", {"params": [("event", "up"), ("event", "bogus event")], "json": up}),
        ("ingest", "chirpstack", {"json": up}),
        ("ingest", "chirpstack", {"params": {"event": ""}, "json": up}),
        ("ingest", "chirpstack", {"params": {"event": "join"}, "json": {"deviceInfo": {"devEui": eui}}}),
        ("ingest", "ttn", {"content": b"", "headers": json_headers}),
        ("ingest", "ttn", {"content": b'{"a": NaN}', "headers": json_headers}),
        ("ingest", "ttn", {"json": {"end_device_ids": {"dev_eui": "xyz"}, "uplink_message": {}}}),
        ("ingest", "ttn", {"json": {"end_device_ids": {"dev_eui": eui}, "uplink_message": {"frm_payload": "!"}}}),
        ("admin", "ttn", {"json": stored}),
        ("operator", "chirpstack", {"params": {"event": "up"}, "json": up}),
        (None, "ttn", {"json": stored}),
        ("wrong", "chirpstack", {"params": {"event": "up"}, "json": up}),
    ]
    tokens = {"ingest": server.ingest_token, "admin": server.admin_token, "operator": server.operator_token,
              "wrong": "not-a-key", None: None}
    answers = []
    for token, route, request in cases:
        real, plain = (TTN, PLAIN_TTN) if route == "ttn" else (CHIRPSTACK, PLAIN_CHIRPSTACK)
        with server.client(tokens[token]) as client:
            ours = _answer(client.post(real, **request))
            theirs = _answer(client.post(plain, **request))
        assert ours == theirs, (token, route, request)
        answers.append(ours[0])
    assert answers[:2] == [200, 200] and {400, 401, 403, 422} <= set(answers), answers
