"""``GET /api/v1/live`` over real WebSockets, with positions ingested through the TTS webhook.

A real uvicorn server on loopback, real ``websockets`` clients, uplinks encoded by the codec and
posted to ``/api/v1/ingest/ttn`` with the ingest key, so each position travels the production
path: webhook -> pipeline -> ``LiveHub`` -> socket. Two facilities (A: the default facility,
mapped from application ``app-a``; B: ``app-b``) check the facility scoping of issue #4. The
cross-process test runs two apps on one database, fanned out through the Redis of the machine
(127.0.0.1:6379; under ``CI`` a Redis that is down fails the test instead of skipping it). The
hub itself (drop-oldest counter, filters, Redis outage) is tested directly at the end.
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import websockets
from prometheus_client import REGISTRY
from sqlalchemy import select

from app.api.app import create_app
from app.common.time import rfc3339_ms
from app.db.models import Badge
from app.notify.live import ALERT, MUSTER, POSITION, LiveFilter, LiveHub, LiveMessage
from app.tracks.reads import read_track
from fusion.uplink import Fix, Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.api.conftest import (
    ADMIN_TOKEN,
    INGEST_TOKEN,
    OPERATOR_TOKEN,
    ORIGIN_A,
    ORIGIN_B,
    create_key,
    make_settings,
    two_facilities,
)
from tests.conftest import BACKENDS, backend_database
from tests.live_server import free_port, live_server

TTN = "/api/v1/ingest/ttn"
REDIS_URL = os.environ.get("TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
RECV_TIMEOUT_S = 10.0
M_PER_DEG_LAT = 111_320.0


# ----------------------------------------------------------------------------- deployment


@dataclass
class LiveDeployment:
    base_url: str
    app: Any
    settings: Any
    database_url: str
    facility_a: int
    facility_b: int
    tokens: dict[str, str] = field(default_factory=dict)

    @property
    def ws_url(self) -> str:
        return self.base_url.replace("http://", "ws://") + "/api/v1/live"


def _setup_facilities(base_url: str, app: Any) -> tuple[int, int, dict[str, str]]:
    """Facility B (application app-b), A mapped from app-a, manager keys of both, B's ingest key."""
    operator = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=30)
    admin_a = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}, timeout=30)
    with operator, admin_a:
        facility_a, facility_b = two_facilities(operator, app, f"live-b-{uuid.uuid4().hex[:6]}")
        tokens = {"operator": OPERATOR_TOKEN, "admin_a": ADMIN_TOKEN, "ingest_a": INGEST_TOKEN}
        for name, client, role, facility in [
            ("manager_a", admin_a, "manager", None),
            ("manager_b", operator, "manager", facility_b),
            ("ingest_b", operator, "ingest", facility_b),
            ("revoked", operator, "manager", facility_a),
        ]:
            key_id, tokens[name] = create_key(client, role, f"live-{name}", facility)
            if name == "revoked":
                assert operator.delete(f"/api/v1/keys/{key_id}").status_code == 200
    return facility_a, facility_b, tokens


@contextmanager
def two_facility_deployment(backend: str, prefix: str, **overrides: Any) -> Iterator[LiveDeployment]:
    """A migrated database of ``backend``, a live server on it (settings ``overrides``) and the
    two facilities with their keys of ``_setup_facilities``."""
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        with backend_database(backend, Path(tmp)) as database_url:
            upgrade(database_url)
            settings = make_settings(database_url, **overrides)
            app = create_app(settings)
            with live_server(app) as base_url:
                facility_a, facility_b, tokens = _setup_facilities(base_url, app)
                yield LiveDeployment(base_url, app, settings, database_url, facility_a, facility_b, tokens)


@pytest.fixture(scope="module", params=BACKENDS)
def deployment(request: pytest.FixtureRequest) -> Iterator[LiveDeployment]:
    with two_facility_deployment(request.param, "bt-live-") as deployment:
        yield deployment


# ----------------------------------------------------------------------------- walks and clients


def _eui(prefix: str) -> str:
    return prefix + secrets.token_hex(7)


def _walk(origin: tuple[float, float], count: int, *, start_s: int | None = None) -> list[Uplink]:
    """``count`` 30-s uplinks walking north, each with a fix 1 s in (so every one yields points)."""
    start_s = start_s if start_s is not None else int(time.time()) - 40 * count - 60
    uplinks = []
    for index in range(count):
        lat = round(origin[0] + index * 20.0 / M_PER_DEG_LAT, 7)
        fix = Fix(offset_s=1.0, lat=lat, lon=origin[1], alt_m=10, hacc_m=3.0, course_deg=0.0, cacc_deg=10)
        segments = (Segment(20, 15.0, 6.0, 0.5), Segment(0, 15.0, 0.0, 0.0))
        uplinks.append(Uplink(t0=start_s + 30 * index, segments=segments, fix=fix))
    return uplinks


def _ttn_bodies(dev_eui: str, application_id: str, uplinks: list[Uplink], first_f_cnt: int = 0) -> list[dict]:
    return [
        ttn_uplink_body(
            dev_eui=dev_eui, f_cnt=first_f_cnt + index, payload=encode_uplink(uplink),
            received_at=datetime.fromtimestamp(uplink.end_s + 1.5, UTC), application_id=application_id,
        )
        for index, uplink in enumerate(uplinks)
    ]


async def _post(base_url: str, token: str, bodies: list[dict]) -> None:
    async with httpx.AsyncClient(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as client:
        for body in bodies:
            response = await client.post(TTN, json=body)
            assert response.status_code == 200 and response.json()["status"] == "processed", response.text


class Stream:
    """A connected client that records everything it receives."""

    def __init__(self, connection: Any) -> None:
        self.connection = connection
        self.received: list[dict[str, Any]] = []

    async def until(self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float = RECV_TIMEOUT_S) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no matching message within {timeout_s} s; got {self.received[-5:]}")
            message = json.loads(await asyncio.wait_for(self.connection.recv(), remaining))
            self.received.append(message)
            if predicate(message):
                return message

    async def request(self, body: Any, reply_type: str) -> dict[str, Any]:
        await self.connection.send(body if isinstance(body, str | bytes) else json.dumps(body))
        return await self.until(lambda message: message["type"] in (reply_type, "error"))

    def positions(self) -> list[dict[str, Any]]:
        return [message for message in self.received if message["type"] == POSITION]


def _connect(url: str, token: str | None = None, *, query: str = "", header: bool = True) -> Any:
    headers = {"Authorization": f"Bearer {token}"} if token and header else None
    if token and not header:
        query = f"token={token}" + (f"&{query}" if query else "")
    return websockets.connect(url + (f"?{query}" if query else ""), additional_headers=headers)


def _position_of(badge: str, uplink: Uplink) -> Callable[[dict[str, Any]], bool]:
    stamp = rfc3339_ms(uplink.end_s)
    return lambda message: message["type"] == POSITION and message["badge"] == badge and message["time"] == stamp


def _stored_track(app: Any, dev_eui: str) -> Any:
    with app.state.session_factory() as session:
        badge = session.scalar(select(Badge).where(Badge.dev_eui == dev_eui))
        assert badge is not None
        now = datetime.now(UTC)
        return read_track(session, badge.id, now - timedelta(days=1), now + timedelta(hours=1))


def _assert_positions_match_track(app: Any, stream: Stream, dev_eui: str, uplinks: list[Uplink],
                                  facility_id: int) -> None:
    """One message per uplink, at its last new point, equal to the stored track point there."""
    messages = [message for message in stream.positions() if message["badge"] == dev_eui]
    assert [message["time"] for message in messages] == [rfc3339_ms(uplink.end_s) for uplink in uplinks]
    track = _stored_track(app, dev_eui)
    for message, uplink in zip(messages, uplinks, strict=True):
        (index,) = np.flatnonzero(np.abs(track.time_s - uplink.end_s) < 1e-6)
        assert message["lat"] == pytest.approx(float(track.lat_deg[index]), abs=1e-9)
        assert message["lon"] == pytest.approx(float(track.lon_deg[index]), abs=1e-9)
        assert message["accuracy_m"] == pytest.approx(float(track.accuracy_m[index]), abs=0.01)
        assert message["heading_deg"] == pytest.approx(float(track.heading_deg[index]), abs=0.01)
        assert message["facility_id"] == facility_id


# ----------------------------------------------------------------------------- facility scoping


def test_each_facility_sees_its_own_badges_only(deployment: LiveDeployment) -> None:
    a_badge, b_badge = _eui("a1"), _eui("b1")
    a_walk, b_walk = _walk(ORIGIN_A, 4), _walk(ORIGIN_B, 3)
    a_bodies, b_bodies = _ttn_bodies(a_badge, "app-a", a_walk), _ttn_bodies(b_badge, "app-b", b_walk)
    url, tokens = deployment.ws_url, deployment.tokens

    async def run() -> dict[str, Stream]:
        async with (
            _connect(url, tokens["manager_a"]) as manager_a,
            _connect(url, tokens["manager_b"], header=False) as manager_b,  # ?token= (browsers)
            _connect(url, tokens["admin_a"]) as admin_a,
            _connect(url, tokens["operator"]) as operator,
            _connect(url, tokens["operator"], query=f"facility={deployment.facility_b}") as operator_b,
        ):
            streams = {name: Stream(connection) for name, connection in [
                ("manager_a", manager_a), ("manager_b", manager_b), ("admin_a", admin_a),
                ("operator", operator), ("operator_b", operator_b)]}
            # A's walk but its last uplink, B's walk, then A's last uplink: anything of the other
            # facility that leaked would arrive before the message each client waits for.
            await _post(deployment.base_url, INGEST_TOKEN, a_bodies[:-1])
            await _post(deployment.base_url, INGEST_TOKEN, b_bodies)
            await _post(deployment.base_url, INGEST_TOKEN, a_bodies[-1:])
            await streams["manager_a"].until(_position_of(a_badge, a_walk[-1]))
            await streams["admin_a"].until(_position_of(a_badge, a_walk[-1]))
            await streams["manager_b"].until(_position_of(b_badge, b_walk[-1]))
            await streams["operator_b"].until(_position_of(b_badge, b_walk[-1]))
            await streams["operator"].until(_position_of(a_badge, a_walk[-1]))
            return streams

    streams = asyncio.run(run())
    badges_seen = {name: {message["badge"] for message in stream.positions()} for name, stream in streams.items()}
    assert badges_seen["manager_a"] == {a_badge}
    assert badges_seen["admin_a"] == {a_badge}
    assert badges_seen["manager_b"] == {b_badge}
    assert badges_seen["operator_b"] == {b_badge}
    assert {a_badge, b_badge} <= badges_seen["operator"]
    _assert_positions_match_track(deployment.app, streams["manager_a"], a_badge, a_walk, deployment.facility_a)
    _assert_positions_match_track(deployment.app, streams["manager_b"], b_badge, b_walk, deployment.facility_b)
    _assert_positions_match_track(deployment.app, streams["operator"], b_badge, b_walk, deployment.facility_b)


def test_opening_a_stream_is_audited(deployment: LiveDeployment) -> None:
    async def run() -> None:
        async with _connect(deployment.ws_url, deployment.tokens["manager_b"]) as connection:
            assert (await Stream(connection).request({"ping": 1}, "pong"))["type"] == "pong"

    asyncio.run(run())
    with httpx.Client(base_url=deployment.base_url, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}) as client:
        params = {"facility": deployment.facility_b, "action": "live"}
        items = client.get("/api/v1/audit", params=params).json()["items"]
    assert items and all(entry["action"] == "live" for entry in items), items
    assert any(entry["facility_id"] == deployment.facility_b for entry in items), items


# ----------------------------------------------------------------------------- subscribe


def test_subscribe_narrows_by_badge_case_insensitively(deployment: LiveDeployment) -> None:
    wanted, other = _eui("a2"), _eui("a3")
    wanted_walk, other_walk = _walk(ORIGIN_A, 3), _walk(ORIGIN_A, 2)
    wanted_bodies, other_bodies = _ttn_bodies(wanted, "app-a", wanted_walk), _ttn_bodies(other, "app-a", other_walk)

    async def run() -> tuple[Stream, Stream, dict, list[Uplink]]:
        async with (
            _connect(deployment.ws_url, deployment.tokens["manager_a"]) as narrowed_connection,
            _connect(deployment.ws_url, deployment.tokens["manager_a"]) as alerts_connection,
        ):
            narrowed, alerts_only = Stream(narrowed_connection), Stream(alerts_connection)
            ack = await narrowed.request({"subscribe": {"badges": [wanted.upper()]}}, "subscribed")
            assert (await alerts_only.request({"subscribe": {"types": ["alert"]}}, "subscribed"))["types"] == ["alert"]
            await _post(deployment.base_url, INGEST_TOKEN, wanted_bodies[:-1])
            await _post(deployment.base_url, INGEST_TOKEN, other_bodies)
            await _post(deployment.base_url, INGEST_TOKEN, wanted_bodies[-1:])
            await narrowed.until(_position_of(wanted, wanted_walk[-1]))
            # Back to every badge: the other badge's next uplink arrives.
            await narrowed.request({"subscribe": {"badges": None}}, "subscribed")
            extra = _walk(ORIGIN_A, 1, start_s=int(other_walk[-1].end_s))
            await _post(deployment.base_url, INGEST_TOKEN, _ttn_bodies(other, "app-a", extra, first_f_cnt=10))
            await narrowed.until(_position_of(other, extra[0]))
            # The positions-free stream answers a ping after all of that, with nothing before it.
            await alerts_only.request({"ping": "after"}, "pong")
            return narrowed, alerts_only, ack, extra

    narrowed, alerts_only, ack, extra = asyncio.run(run())
    assert ack == {"type": "subscribed", "facility_id": deployment.facility_a, "badges": [wanted],
                   "types": [ALERT, MUSTER, POSITION]}
    assert [(m["badge"], m["time"]) for m in narrowed.positions()] == (
        [(wanted, rfc3339_ms(u.end_s)) for u in wanted_walk] + [(other, rfc3339_ms(extra[0].end_s))]
    )
    assert alerts_only.positions() == []


BAD_CLIENT_MESSAGES: list[tuple[str | bytes, str]] = [
    ("not json", "not JSON"),
    ("[]", "one key"),
    ('{"subscribe": {}, "ping": 1}', "one key"),
    ('{"unsubscribe": {}}', "unknown message"),
    ('{"subscribe": 1}', "must be an object"),
    ('{"subscribe": {"badge": ["a000000000000001"]}}', "unknown subscribe field"),
    ('{"subscribe": {"badges": "a000000000000001"}}', "must be a list"),
    ('{"subscribe": {"badges": ["a0000000000001"]}}', "16 hex digits"),
    ('{"subscribe": {"badges": [12]}}', "16 hex digits"),
    ('{"subscribe": {"types": ["positions"]}}', "unknown type"),
    ('{"subscribe": {"types": "position"}}', "must be a list"),
    (b'{"ping": 1}', "not binary"),
    ("x" * 70_000, "longer than"),
    ("[" * 10_000 + "]" * 10_000, "nested too deeply"),
    ('{"ping": ' + "{\"a\": " * 5_000 + "1" + "}" * 5_001, "nested too deeply"),
    ('{"ping": NaN}', "not JSON"),
    ('{"ping": -Infinity}', "not JSON"),
    ('{"auth": "anything"}', "already authenticated"),
    ('{"auth": 7}', "must be the API key"),
]


def test_bad_client_messages_get_an_error_and_keep_the_connection(deployment: LiveDeployment) -> None:
    badge = _eui("a4")
    walk = _walk(ORIGIN_A, 2)

    async def run() -> tuple[list[dict], Stream]:
        async with _connect(deployment.ws_url, deployment.tokens["manager_a"]) as connection:
            stream = Stream(connection)
            await stream.request({"subscribe": {"badges": [badge]}}, "subscribed")
            replies = [await stream.request(text, "error") for text, _ in BAD_CLIENT_MESSAGES]
            # Still connected, still subscribed to the badge as before the bad messages.
            await _post(deployment.base_url, INGEST_TOKEN, _ttn_bodies(badge, "app-a", walk))
            await stream.until(_position_of(badge, walk[-1]))
            return replies, stream

    replies, stream = asyncio.run(run())
    for reply, (text, expected) in zip(replies, BAD_CLIENT_MESSAGES, strict=True):
        assert reply["type"] == "error" and expected in reply["detail"], (text[:60], reply)
    assert [m["badge"] for m in stream.positions()] == [badge] * len(walk)


# ----------------------------------------------------------------------------- late uplinks


def _parse_time(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def _rest_newest(base_url: str, token: str, dev_eui: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The badge's newest point as the REST API has it: ``position`` of the badge and the last
    feature of its GeoJSON track."""
    with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as client:
        badge = client.get(f"/api/v1/badges/{dev_eui}")
        track = client.get(f"/api/v1/badges/{dev_eui}/track")
    assert badge.status_code == 200 and track.status_code == 200, (badge.text, track.text[:300])
    return badge.json()["position"], track.json()["features"][-1]


async def _post_one(base_url: str, token: str, body: dict) -> str:
    """Post one webhook body; its ingest status (``processed``, ``late``, ...)."""
    async with httpx.AsyncClient(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as client:
        response = await client.post(TTN, json=body)
    assert response.status_code == 200, response.text
    return str(response.json()["status"])


def _between(stream: Stream, badge: str, after: Uplink, before: Uplink) -> list[dict[str, Any]]:
    """The badge's position messages received after the one of ``after`` and before ``before``'s."""
    messages = [message for message in stream.positions() if message["badge"] == badge]
    times = [message["time"] for message in messages]
    first, last = times.index(rfc3339_ms(after.end_s)), times.index(rfc3339_ms(before.end_s))
    return messages[first + 1:last]


def test_replayed_late_uplink_publishes_the_badges_recomputed_newest_position(deployment: LiveDeployment) -> None:
    """Uplink 1 of A's walk arrives after 2-4: the replay recomputes every point after it, and the
    stream gets exactly one position, the badge's new newest point as stored (REST), before the
    next in-order uplink (5) is posted; facility B's stream gets none of it."""
    a_badge, b_badge = _eui("a9"), _eui("b9")
    a_walk, b_walk = _walk(ORIGIN_A, 6), _walk(ORIGIN_B, 1)
    a_bodies, b_bodies = _ttn_bodies(a_badge, "app-a", a_walk), _ttn_bodies(b_badge, "app-b", b_walk)
    base_url, tokens = deployment.base_url, deployment.tokens

    async def run() -> tuple[Stream, Stream, dict, dict, dict]:
        async with (
            _connect(deployment.ws_url, tokens["manager_a"]) as a_connection,
            _connect(deployment.ws_url, tokens["manager_b"]) as b_connection,
        ):
            manager_a, manager_b = Stream(a_connection), Stream(b_connection)
            await _post(base_url, INGEST_TOKEN, [a_bodies[0], *a_bodies[2:5]])
            await manager_a.until(_position_of(a_badge, a_walk[4]))
            shown, _ = await asyncio.to_thread(_rest_newest, base_url, tokens["manager_a"], a_badge)
            await _post(base_url, INGEST_TOKEN, [a_bodies[1]])  # late: replayed, answered 'processed'
            stored, last_feature = await asyncio.to_thread(_rest_newest, base_url, tokens["manager_a"], a_badge)
            # Sentinels: the next in-order uplink of A, and one of B (what B's stream would get
            # after anything of A's that leaked).
            await _post(base_url, INGEST_TOKEN, a_bodies[5:] + b_bodies)
            await manager_a.until(_position_of(a_badge, a_walk[5]))
            await manager_b.until(_position_of(b_badge, b_walk[0]))
            return manager_a, manager_b, shown, stored, last_feature

    manager_a, manager_b, shown, stored, last_feature = asyncio.run(run())
    assert stored != shown, "the replay did not change the newest point: nothing to check"
    (message,) = _between(manager_a, a_badge, a_walk[4], a_walk[5])
    assert set(message) == {"type", "badge", "time", "lat", "lon", "accuracy_m", "heading_deg", "facility_id"}
    assert message["facility_id"] == deployment.facility_a
    assert abs((_parse_time(message["time"]) - _parse_time(stored["time"])).total_seconds()) < 1e-3
    assert message["time"] == rfc3339_ms(_parse_time(last_feature["properties"]["time"]).timestamp())
    assert message["lat"] == pytest.approx(stored["lat"], abs=1e-9)
    assert message["lon"] == pytest.approx(stored["lon"], abs=1e-9)
    assert [message["lon"], message["lat"]] == pytest.approx(last_feature["geometry"]["coordinates"], abs=1e-7)
    assert message["accuracy_m"] == pytest.approx(stored["accuracy_m"], abs=0.01)
    assert message["heading_deg"] == pytest.approx(stored["heading_deg"], abs=0.01)
    assert {m["badge"] for m in manager_b.positions()} == {b_badge}


def test_late_uplink_outside_the_replay_window_publishes_nothing(deployment: LiveDeployment) -> None:
    """An uplink older than ``replay_window_s`` behind the badge's newest is archived as 'late':
    no track change, so no position message (checked against the next in-order uplink)."""
    badge = _eui("aa")
    walk = _walk(ORIGIN_A, 3)
    start_s = int(walk[1].end_s - deployment.settings.replay_window_s - 600)
    (too_old,) = _walk(ORIGIN_A, 1, start_s=start_s)
    bodies = _ttn_bodies(badge, "app-a", walk)
    late_body = ttn_uplink_body(dev_eui=badge, f_cnt=10, payload=encode_uplink(too_old),
                                received_at=datetime.now(UTC), application_id="app-a")

    async def run() -> tuple[Stream, str]:
        async with _connect(deployment.ws_url, deployment.tokens["manager_a"]) as connection:
            stream = Stream(connection)
            await _post(deployment.base_url, INGEST_TOKEN, bodies[:2])
            await stream.until(_position_of(badge, walk[1]))
            status = await _post_one(deployment.base_url, INGEST_TOKEN, late_body)
            await _post(deployment.base_url, INGEST_TOKEN, bodies[2:])
            await stream.until(_position_of(badge, walk[2]))
            return stream, status

    stream, status = asyncio.run(run())
    assert status == "late"
    assert [m["time"] for m in stream.positions() if m["badge"] == badge] == [rfc3339_ms(u.end_s) for u in walk]


# ----------------------------------------------------------------------------- auth


async def _rejection(url: str, token: str | None, *, query: str = "", header: bool = True) -> int | str:
    try:
        async with _connect(url, token, query=query, header=header) as connection:
            return f"accepted: {await connection.recv()}"
    except websockets.InvalidStatus as error:
        return error.response.status_code


def test_handshake_rejections(deployment: LiveDeployment) -> None:
    url, tokens = deployment.ws_url, deployment.tokens
    cases = {
        "wrong token": ("bt_00000000_" + "0" * 43, ""),
        "revoked key": (tokens["revoked"], ""),
        "ingest key": (tokens["ingest_a"], ""),
        "ingest key of B": (tokens["ingest_b"], ""),
        "manager of B asking for A": (tokens["manager_b"], f"facility={deployment.facility_a}"),
        "facility not an integer": (tokens["operator"], "facility=abc"),
        "facility zero": (tokens["operator"], "facility=0"),
    }

    async def run() -> dict[str, int | str]:
        return {name: await _rejection(url, token, query=query) for name, (token, query) in cases.items()}

    results = asyncio.run(run())
    assert all(isinstance(code, int) and 400 <= code < 500 for code in results.values()), results


def test_a_token_in_the_first_message_opens_the_stream(deployment: LiveDeployment) -> None:
    """No token in the handshake: the stream is accepted, ``{"auth": token}`` first authenticates
    it (``authenticated``), and it then streams like any other."""
    badge = _eui("a7")
    walk = _walk(ORIGIN_A, 2)

    async def run() -> tuple[dict, dict, Stream]:
        async with _connect(deployment.ws_url) as connection:
            stream = Stream(connection)
            authenticated = await stream.request({"auth": deployment.tokens["manager_a"]}, "authenticated")
            subscribed = await stream.request({"subscribe": {"badges": [badge]}}, "subscribed")
            await _post(deployment.base_url, INGEST_TOKEN, _ttn_bodies(badge, "app-a", walk))
            await stream.until(_position_of(badge, walk[-1]))
            return authenticated, subscribed, stream

    authenticated, subscribed, stream = asyncio.run(run())
    assert authenticated == {"type": "authenticated", "facility_id": deployment.facility_a}
    assert subscribed["facility_id"] == deployment.facility_a
    assert [m["badge"] for m in stream.positions()] == [badge] * len(walk)


async def _first_message_close(url: str, first: str | None, *, query: str = "") -> tuple[int | None, str]:
    async with _connect(url, query=query) as connection:
        if first is not None:
            await connection.send(first)
        try:
            message = await asyncio.wait_for(connection.recv(), RECV_TIMEOUT_S)
        except websockets.ConnectionClosed as closed:
            return (closed.rcvd.code if closed.rcvd else None), (closed.rcvd.reason if closed.rcvd else "")
        return None, f"received {message!r}"


def test_a_bad_first_message_closes_the_stream(deployment: LiveDeployment, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.api.routers import live

    monkeypatch.setattr(live, "AUTH_TIMEOUT_S", 0.5)  # the server runs in this process
    url, tokens = deployment.ws_url, deployment.tokens
    cases = {
        "silence": (None, ""),
        "a ping first": ('{"ping": 1}', ""),
        "not JSON": ("hello", ""),
        "wrong token": (json.dumps({"auth": "bt_00000000_" + "0" * 43}), ""),
        "revoked key": (json.dumps({"auth": tokens["revoked"]}), ""),
        "ingest key": (json.dumps({"auth": tokens["ingest_a"]}), ""),
        "manager of B asking for A": (json.dumps({"auth": tokens["manager_b"]}), f"facility={deployment.facility_a}"),
    }

    async def run() -> dict[str, tuple[int | None, str]]:
        return {name: await _first_message_close(url, first, query=query) for name, (first, query) in cases.items()}

    results = asyncio.run(run())
    assert all(code == 1008 for code, _reason in results.values()), results
    assert '{"auth": "<token>"}' in results["silence"][1] and '{"auth": "<token>"}' in results["a ping first"][1]


def test_own_facility_named_explicitly_is_accepted(deployment: LiveDeployment) -> None:
    async def run() -> dict:
        async with _connect(deployment.ws_url, deployment.tokens["manager_b"],
                            query=f"facility={deployment.facility_b}", header=False) as connection:
            return await Stream(connection).request({"subscribe": {}}, "subscribed")

    ack = asyncio.run(run())
    assert ack["facility_id"] == deployment.facility_b and ack["badges"] is None


def test_revoking_a_key_closes_its_open_stream(deployment: LiveDeployment, monkeypatch: pytest.MonkeyPatch) -> None:
    import app.api.routers.live as live_route

    monkeypatch.setattr(live_route, "KEY_RECHECK_S", 0.1)  # production: a minute
    with httpx.Client(base_url=deployment.base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as admin:
        created = admin.post("/api/v1/keys", json={"role": "manager", "name": "live-to-revoke"})
        assert created.status_code == 201, created.text

        async def run() -> tuple[int | None, str | None, dict]:
            async with _connect(deployment.ws_url, created.json()["token"]) as connection:
                pong = await Stream(connection).request({"ping": "before"}, "pong")
                await asyncio.sleep(0.3)  # still open after a few re-checks of an active key
                assert (await Stream(connection).request({"ping": "still"}, "pong"))["ping"] == "still"
                revoked = await asyncio.to_thread(admin.delete, f"/api/v1/keys/{created.json()['id']}")
                assert revoked.status_code == 200, revoked.text
                await asyncio.wait_for(connection.wait_closed(), 5)
                return connection.close_code, connection.close_reason, pong

        code, reason, pong = asyncio.run(run())
    assert pong["ping"] == "before"
    assert code == 1008 and reason == "API key revoked"


# ----------------------------------------------------------------------------- shutdown


def test_server_shutdown_closes_streams_cleanly(database_url: str) -> None:
    app = create_app(make_settings(database_url))
    server = live_server(app)
    base_url = server.__enter__()
    url = base_url.replace("http://", "ws://") + "/api/v1/live"

    async def run() -> tuple[int | None, float]:
        async with _connect(url, OPERATOR_TOKEN) as connection:
            await Stream(connection).request({"ping": 0}, "pong")
            started = time.monotonic()
            await asyncio.to_thread(server.__exit__, None, None, None)
            await asyncio.wait_for(connection.wait_closed(), 10)
            return connection.close_code, time.monotonic() - started

    close_code, elapsed_s = asyncio.run(run())
    assert close_code in (1001, 1012), close_code  # going away / service restart
    assert elapsed_s < 5.0
    assert app.state.live.subscriber_count == 0


# ----------------------------------------------------------------------------- across processes (Redis)


def _redis_available() -> bool:
    import redis

    try:
        client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1)
        try:
            return bool(client.ping())
        finally:
            client.close()
    except redis.RedisError:
        return False


@pytest.fixture
def redis_url() -> str:
    if not _redis_available():
        if os.environ.get("CI"):
            pytest.fail(f"Redis at {REDIS_URL} is down; CI must provide it (.ci/run starts it)")
        pytest.skip(f"Redis at {REDIS_URL} not reachable")
    return REDIS_URL


def test_positions_cross_app_instances_through_redis(database_url: str, redis_url: str) -> None:
    channel = f"badgetrack-test:{uuid.uuid4().hex}"  # parallel test runs share the Redis
    overrides = {"BADGETRACK_REDIS_URL": redis_url, "BADGETRACK_REDIS_CHANNEL": channel}
    viewer_app = create_app(make_settings(database_url, **overrides))
    ingest_app = create_app(make_settings(database_url, **overrides))  # e.g. another worker or host
    badge, local_badge = _eui("a5"), _eui("a6")
    walk, local_walk = _walk(ORIGIN_A, 3), _walk(ORIGIN_A, 1)

    with live_server(viewer_app) as viewer_url, live_server(ingest_app, port=free_port()) as ingest_url:
        assert viewer_app.state.live.wait_listening(10), "viewer's Redis listener did not subscribe"
        url = viewer_url.replace("http://", "ws://") + "/api/v1/live"

        async def run() -> Stream:
            async with _connect(url, ADMIN_TOKEN) as connection:
                stream = Stream(connection)
                await _post(ingest_url, INGEST_TOKEN, _ttn_bodies(badge, "site-badges", walk))
                await stream.until(_position_of(badge, walk[-1]))
                # The viewer's own ingests go through Redis too, and arrive once.
                await _post(viewer_url, INGEST_TOKEN, _ttn_bodies(local_badge, "site-badges", local_walk))
                await stream.until(_position_of(local_badge, local_walk[-1]))
                await stream.request({"ping": "done"}, "pong")
                return stream

        stream = asyncio.run(run())
        ingest_stats, viewer_stats = ingest_app.state.live.stats(), viewer_app.state.live.stats()
    assert [(m["badge"], m["time"]) for m in stream.positions()] == (
        [(badge, rfc3339_ms(u.end_s)) for u in walk] + [(local_badge, rfc3339_ms(u.end_s)) for u in local_walk]
    )
    assert ingest_stats["redis_published"] == len(walk) and ingest_stats["redis_errors"] == 0
    assert viewer_stats["redis_received"] >= len(walk) + len(local_walk)


def test_replayed_position_crosses_app_instances_through_redis(database_url: str, redis_url: str) -> None:
    """A replay's newest position takes the in-order positions' path: another app instance's
    stream gets it through Redis, once, equal to the badge's stored position."""
    channel = f"badgetrack-test:{uuid.uuid4().hex}"
    overrides = {"BADGETRACK_REDIS_URL": redis_url, "BADGETRACK_REDIS_CHANNEL": channel}
    viewer_app = create_app(make_settings(database_url, **overrides))
    ingest_app = create_app(make_settings(database_url, **overrides))
    badge = _eui("ab")
    walk = _walk(ORIGIN_A, 5)
    bodies = _ttn_bodies(badge, "site-badges", walk)

    with live_server(viewer_app) as viewer_url, live_server(ingest_app, port=free_port()) as ingest_url:
        assert viewer_app.state.live.wait_listening(10), "viewer's Redis listener did not subscribe"
        url = viewer_url.replace("http://", "ws://") + "/api/v1/live"

        async def run() -> tuple[Stream, dict]:
            async with _connect(url, ADMIN_TOKEN) as connection:
                stream = Stream(connection)
                await _post(ingest_url, INGEST_TOKEN, [bodies[0], *bodies[2:4]])
                await stream.until(_position_of(badge, walk[3]))
                await _post(ingest_url, INGEST_TOKEN, [bodies[1]])  # late: replayed
                stored, _ = await asyncio.to_thread(_rest_newest, viewer_url, ADMIN_TOKEN, badge)
                await _post(ingest_url, INGEST_TOKEN, bodies[4:])
                await stream.until(_position_of(badge, walk[4]))
                return stream, stored

        stream, stored = asyncio.run(run())
    (message,) = _between(stream, badge, walk[3], walk[4])
    assert abs((_parse_time(message["time"]) - _parse_time(stored["time"])).total_seconds()) < 1e-3
    assert (message["lat"], message["lon"]) == pytest.approx((stored["lat"], stored["lon"]), abs=1e-9)

def test_positions_from_a_badgetrack_mqtt_process_reach_serve_through_redis(database_url: str, redis_url: str) -> None:
    """The production split: ``badgetrack mqtt`` (a real subprocess) ingests, serve streams."""
    from ingest.chirpstack import chirpstack_up_body
    from tests.mqtt.broker import broker_options, forget_session, publish, unique

    options = broker_options(client_id=unique("bt-live-mqtt"))
    channel = f"badgetrack-test:{uuid.uuid4().hex}"
    overrides = {"BADGETRACK_REDIS_URL": redis_url, "BADGETRACK_REDIS_CHANNEL": channel}
    settings = make_settings(database_url, **overrides)
    application_id = unique("live-app")
    badge = _eui("a8")
    walk = _walk(ORIGIN_A, 3)
    topic = f"application/{application_id}/device/{badge}/event/up"
    messages = [
        (topic, json.dumps(chirpstack_up_body(
            dev_eui=badge, f_cnt=index, payload=encode_uplink(uplink),
            received_at=datetime.fromtimestamp(uplink.end_s + 1.5, UTC), application_id=application_id,
        )).encode())
        for index, uplink in enumerate(walk)
    ]
    env = {**os.environ, "DATABASE_URL": database_url, "BADGETRACK_ORIGIN": f"{ORIGIN_A[0]},{ORIGIN_A[1]}",
           "BADGETRACK_LOG_LEVEL": "WARNING", **overrides}
    command = [str(Path(sys.executable).with_name("badgetrack")), "mqtt",
               "--url", f"mqtt://{options.host}:{options.port}", "--client-id", options.client_id,
               "--workers", "1", "--topic", f"application/{application_id}/device/+/event/+"]
    app = create_app(settings)
    with live_server(app) as base_url:
        assert app.state.live.wait_listening(10), "serve's Redis listener did not subscribe"
        url = base_url.replace("http://", "ws://") + "/api/v1/live"
        process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            async def run() -> Stream:
                async with _connect(url, OPERATOR_TOKEN) as connection:
                    stream = Stream(connection)
                    # Until the subprocess has subscribed, the broker drops what we publish; a
                    # repeat is a duplicate to the pipeline, so the first uplink is resent.
                    deadline = time.monotonic() + 30.0
                    while True:
                        assert process.poll() is None, process.stderr.read().decode()  # type: ignore[union-attr]
                        await asyncio.to_thread(publish, options, messages[:1])
                        try:
                            await stream.until(_position_of(badge, walk[0]), timeout_s=0.5)
                            break
                        except (AssertionError, TimeoutError):
                            assert time.monotonic() < deadline, "badgetrack mqtt never streamed a position"
                    await asyncio.to_thread(publish, options, messages[1:])
                    await stream.until(_position_of(badge, walk[-1]))
                    return stream

            stream = asyncio.run(run())
        finally:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            forget_session(options)
    assert [m["time"] for m in stream.positions() if m["badge"] == badge] == [rfc3339_ms(u.end_s) for u in walk]
    assert process.returncode == 0


def test_redis_outage_does_not_stop_ingest_or_the_local_stream(database_url: str) -> None:
    dead_redis = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    app = create_app(make_settings(database_url, BADGETRACK_REDIS_URL=dead_redis))
    badge = _eui("a7")
    walk = _walk(ORIGIN_A, 2)
    with live_server(app) as base_url:
        url = base_url.replace("http://", "ws://") + "/api/v1/live"

        async def run() -> tuple[Stream, float]:
            async with _connect(url, ADMIN_TOKEN) as connection:
                stream = Stream(connection)
                started = time.monotonic()
                await _post(base_url, INGEST_TOKEN, _ttn_bodies(badge, "site-badges", walk))
                ingest_s = time.monotonic() - started
                await stream.until(_position_of(badge, walk[-1]))
                return stream, ingest_s

        stream, ingest_s = asyncio.run(run())
        stats = app.state.live.stats()
    assert [m["time"] for m in stream.positions()] == [rfc3339_ms(u.end_s) for u in walk]
    assert stats["redis_errors"] >= 1 and stats["redis_published"] == 0
    assert ingest_s < 5.0  # not waiting for Redis timeouts per uplink


# ----------------------------------------------------------------------------- the hub itself


def _message(facility_id: int | None, badge: str, index: int, type_: str = POSITION) -> LiveMessage:
    return LiveMessage.make(type_, facility_id, badge, {"time": rfc3339_ms(1.7e9 + index), "index": index})


def _dropped_total() -> float:
    return REGISTRY.get_sample_value("badgetrack_live_messages_dropped_total") or 0.0


def test_slow_subscriber_drops_oldest_and_counts_without_holding_up_others() -> None:
    dropped_before = _dropped_total()

    async def run() -> tuple[list[int], list[int], int, int, dict]:
        hub = LiveHub()
        hub.start(asyncio.get_running_loop())
        slow = hub.subscribe(LiveFilter(facility_id=1), max_queued=4)
        fast = hub.subscribe(LiveFilter(facility_id=1), max_queued=100)
        publisher = threading.Thread(target=lambda: [hub.publish(_message(1, "a" * 16, i)) for i in range(10)])
        publisher.start()
        publisher.join()
        for _ in range(100):  # deliveries are scheduled on this loop by the publishing thread
            if len(fast) == 10:
                break
            await asyncio.sleep(0.01)
        fast_got = [json.loads((await fast.get()).text)["index"] for _ in range(10)]  # type: ignore[union-attr]
        slow_got = []
        while (message := slow.get_nowait()) is not None:
            slow_got.append(json.loads(message.text)["index"])
        stats = hub.stats()
        hub.stop()
        return fast_got, slow_got, slow.dropped, fast.dropped, stats

    fast_got, slow_got, slow_dropped, fast_dropped, stats = asyncio.run(run())
    assert fast_got == list(range(10)) and fast_dropped == 0
    assert slow_got == [6, 7, 8, 9] and slow_dropped == 6  # the newest kept, the oldest counted
    assert stats["dropped"] == 6 and stats["published"] == 10 and stats["delivered"] == 20
    assert _dropped_total() - dropped_before == 6  # what /metrics shows operators


def test_hub_routes_by_facility_badge_and_type_and_closes_on_stop() -> None:
    async def run() -> tuple[dict[str, list[str]], bool]:
        hub = LiveHub()
        hub.start(asyncio.get_running_loop())
        subscriptions = {
            "facility 1": hub.subscribe(LiveFilter(facility_id=1)),
            "facility 2": hub.subscribe(LiveFilter(facility_id=2)),
            "all": hub.subscribe(LiveFilter(facility_id=None)),
            "badge b of 1": hub.subscribe(LiveFilter(facility_id=1).narrowed(["B" * 16], None)),
            "alerts of 1": hub.subscribe(LiveFilter(facility_id=1).narrowed(None, [ALERT])),
            "nothing": hub.subscribe(LiveFilter(facility_id=1).narrowed([], None)),
        }
        hub.publish(_message(1, "a" * 16, 0))
        hub.publish(_message(1, "b" * 16, 1))
        hub.publish(_message(2, "a" * 16, 2))
        hub.publish_alert(1, "a" * 16, {"kind": "panic", "time": rfc3339_ms(1.7e9)})
        await asyncio.sleep(0.05)
        got = {}
        for name, subscription in subscriptions.items():
            got[name] = []
            while (message := subscription.get_nowait()) is not None:
                got[name].append(f"{message.type}:{message.facility_id}:{message.badge[0]}")  # type: ignore[index]
        waiter = asyncio.create_task(subscriptions["all"].get())
        await asyncio.sleep(0)
        hub.stop()
        return got, await asyncio.wait_for(waiter, 1) is None

    got, closed = asyncio.run(run())
    assert got["facility 1"] == ["position:1:a", "position:1:b", "alert:1:a"]
    assert got["facility 2"] == ["position:2:a"]
    assert got["all"] == ["position:1:a", "position:1:b", "position:2:a", "alert:1:a"]
    assert got["badge b of 1"] == ["position:1:b"]
    assert got["alerts of 1"] == ["alert:1:a"]
    assert got["nothing"] == []
    assert closed  # a waiting sender sees the end of its subscription at shutdown


def test_wire_format_round_trips_and_rejects_garbage() -> None:
    message = LiveMessage.make(POSITION, 3, "ABCDEF0123456789", {"time": "2026-12-12T14:04:58.500Z", "lat": 1.5})
    assert LiveMessage.from_wire(message.text.encode()) == message
    assert json.loads(message.text)["badge"] == "abcdef0123456789"
    for garbage in (b"\xff", b"[]", b'{"type": "nope"}', b'{"type": "position", "facility_id": "1"}',
                    b'{"type": "position", "facility_id": true}', b'{"type": "alert", "badge": 5}'):
        with pytest.raises(ValueError):
            LiveMessage.from_wire(garbage)
    with pytest.raises(ValueError):
        LiveMessage.make(POSITION, 1, None, {"lat": float("nan")})
