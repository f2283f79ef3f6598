"""API keys cached in memory (app/access/key_cache.py), against a real server on loopback: a key
revoked elsewhere (another process, the CLI) stops working within the TTL; one revoked through
this server's API stops at once; with a TTL of 0 every request looks its key up."""

from __future__ import annotations

import time
from datetime import UTC, datetime

import httpx
from sqlalchemy import select

from app.access.keys import hash_token, revoke_key
from app.db.engine import make_engine, make_session_factory
from app.db.models import ApiKey
from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import Server, serve

_PAYLOAD = encode_uplink(Uplink(t0=int(time.time()) - 60, segments=(Segment(5, 10.0, 2.0, 0.0),)))


def _ingest_key(server: Server) -> tuple[int, str]:
    with server.admin() as admin:
        created = admin.post("/api/v1/keys", json={"role": "ingest", "name": "cached"})
    assert created.status_code == 201, created.text
    return created.json()["id"], created.json()["token"]


def _post(server: Server, token: str, f_cnt: int) -> int:
    body = ttn_uplink_body(dev_eui="70b3d5499a0c0001", f_cnt=f_cnt, payload=_PAYLOAD, received_at=datetime.now(UTC))
    with server.client(token) as client:
        return client.post("/api/v1/ingest/ttn", json=body).status_code


def _revoke_in_the_database(database_url: str, key_id: int) -> None:
    """What ``badgetrack keys revoke`` (or another server process) does: not through this server."""
    engine = make_engine(database_url)
    with make_session_factory(engine)() as session:
        revoke_key(session.scalars(select(ApiKey).where(ApiKey.id == key_id)).one())
        session.commit()
    engine.dispose()


def test_a_key_revoked_elsewhere_stops_working_within_the_ttl(database_url: str) -> None:
    ttl_s = 3.0
    with serve(database_url, BADGETRACK_KEY_CACHE_TTL_S=ttl_s) as server:
        key_id, token = _ingest_key(server)
        looked_up = time.monotonic()
        assert _post(server, token, 1) == 200  # looked up, cached
        _revoke_in_the_database(database_url, key_id)
        still_cached = _post(server, token, 2)
        if time.monotonic() - looked_up < ttl_s:
            assert still_cached == 200  # served from the cache: no database round trip
        time.sleep(max(0.0, looked_up + ttl_s + 0.2 - time.monotonic()))
        assert _post(server, token, 3) == 401


def test_a_key_revoked_through_the_api_stops_at_once(database_url: str) -> None:
    with serve(database_url, BADGETRACK_KEY_CACHE_TTL_S=600.0) as server:
        key_id, token = _ingest_key(server)
        assert _post(server, token, 1) == 200
        with server.admin() as admin:
            assert admin.delete(f"/api/v1/keys/{key_id}").status_code == 200
        assert _post(server, token, 2) == 401


def test_without_the_cache_a_revoked_key_is_refused_at_once(database_url: str) -> None:
    with serve(database_url, BADGETRACK_KEY_CACHE_TTL_S=0) as server:
        key_id, token = _ingest_key(server)
        assert _post(server, token, 1) == 200
        _revoke_in_the_database(database_url, key_id)
        assert _post(server, token, 2) == 401
        assert server.app.state.key_cache.get(hash_token(token)) is None


def test_unknown_tokens_are_not_cached(database_url: str) -> None:
    with serve(database_url) as server, httpx.Client(base_url=server.base_url, timeout=30) as client:
        for _ in range(3):
            response = client.get("/api/v1/badges", headers={"Authorization": "Bearer bt_00000000_nope"})
            assert response.status_code == 401
        assert server.app.state.key_cache.get(hash_token("bt_00000000_nope")) is None
