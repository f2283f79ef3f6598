"""The downlink push-URL policy over real HTTP: an ingest key's ``X-Downlink-Push`` must not make the
server a client of internal addresses (GNSS on demand, alert and admin downlinks), a configured
cluster list narrows the hosts, the address rules hold at connection time, and a refused push
never relays the foreign server's body.

The "internal service" is a recorder on loopback: without an allow-list loopback is not public,
so it stands for the metadata service, the database host or any private address.
"""

from __future__ import annotations

import secrets
import time
from datetime import UTC, datetime

import httpx
import pytest
from pydantic import ValidationError
from sqlalchemy import update

from app.db.models import Badge
from app.settings import Settings
from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import Server, serve
from tests.http_recorder import recording_server

TTN = "/api/v1/ingest/ttn"
FIX_NOW = {"commands": [{"cmd": "fix_now"}]}
INTERNAL_BODY = b'{"internal": "db-password=hunter2"}'


def _push_path(dev_eui: str) -> str:
    return f"/api/v3/as/applications/site/webhooks/bt/devices/{dev_eui}/down/push"


def _uplink(server: Server, dev_eui: str, push_url: str) -> None:
    """One uplink whose badge has no position yet: GNSS on demand asks it for a fix at once."""
    payload = encode_uplink(Uplink(t0=int(time.time()) - 60, segments=(Segment(12, 6.3, 7.25, 3.5),)))
    body = ttn_uplink_body(dev_eui=dev_eui, f_cnt=1, payload=payload, received_at=datetime.now(UTC))
    headers = {"X-Downlink-Push": push_url, "X-Downlink-Apikey": "NNSXS.ANY"}
    with server.ingest() as client:
        response = client.post(TTN, json=body, headers=headers)
    assert response.status_code == 200 and response.json()["status"] == "processed", response.text


def _stored_push_url(server: Server, dev_eui: str) -> str | None:
    with server.app.state.session_factory() as session:
        badge = session.query(Badge).filter(Badge.dev_eui == dev_eui).one()
        return badge.downlink_push_url


def _downlink_via_stored(server: Server, dev_eui: str, url: str) -> httpx.Response:
    """An admin downlink after ``url`` was written to the badge row directly, as a URL stored
    before the policy (or under another one) would be: the policy is applied again on sending."""
    with server.app.state.session_factory() as session:
        session.execute(update(Badge).where(Badge.dev_eui == dev_eui).values(downlink_push_url=url))
        session.commit()
    with server.admin() as admin:
        return admin.post(f"/api/v1/badges/{dev_eui}/downlink", json=FIX_NOW)


def test_an_internal_push_url_is_never_followed(database_url: str) -> None:
    dev_eui = secrets.token_hex(8)
    with recording_server(INTERNAL_BODY) as internal, serve(database_url) as server:
        _uplink(server, dev_eui, internal.url(_push_path(dev_eui)))
        time.sleep(1.5)  # GNSS on demand would have POSTed within this second
        assert internal.requests == []
        assert _stored_push_url(server, dev_eui) is None
        with server.admin() as admin:
            refused = admin.post(f"/api/v1/badges/{dev_eui}/downlink", json=FIX_NOW)
        assert refused.status_code == 409, refused.text
        assert internal.requests == []


def test_a_host_outside_the_configured_clusters_is_refused(database_url: str) -> None:
    dev_eui = secrets.token_hex(8)
    with recording_server(INTERNAL_BODY) as internal, serve(
        database_url, BADGETRACK_TTS_HOSTS="eu1.cloud.thethings.network,nam1.cloud.thethings.network",
        BADGETRACK_WEBHOOK_ALLOW_NETWORKS="127.0.0.0/8",
    ) as server:
        _uplink(server, dev_eui, internal.url(_push_path(dev_eui)))
        assert _stored_push_url(server, dev_eui) is None
        refused = _downlink_via_stored(server, dev_eui, internal.url(_push_path(dev_eui)))
        assert refused.status_code == 409 and "BADGETRACK_TTS_HOSTS" in refused.json()["detail"], refused.text
        assert internal.requests == []


def test_addresses_are_checked_again_at_connection_time(database_url: str) -> None:
    """A listed host name that resolves to loopback: ``localhost`` is a known loopback name, refused
    when stored; stored anyway (an earlier policy), it is refused when the connection is opened,
    where the server resolves every host itself, and never reached."""
    dev_eui = secrets.token_hex(8)
    with recording_server(INTERNAL_BODY) as internal, serve(database_url, BADGETRACK_TTS_HOSTS="localhost") as s:
        url = f"http://localhost:{internal.port}{_push_path(dev_eui)}"
        _uplink(s, dev_eui, url)  # localhost itself is refused when stored: nothing kept
        assert _stored_push_url(s, dev_eui) is None
        refused = _downlink_via_stored(s, dev_eui, url)
        assert refused.status_code == 409 and "non-public address" in refused.json()["detail"], refused.text
        assert internal.requests == []


def test_an_allowed_on_premises_stack_is_reached_and_its_refusal_is_not_echoed(database_url: str) -> None:
    dev_eui = secrets.token_hex(8)
    with recording_server(INTERNAL_BODY) as tts, serve(
        database_url, BADGETRACK_WEBHOOK_ALLOW_NETWORKS="127.0.0.1/32", BADGETRACK_FIX_ON_DEMAND="false",
    ) as server:
        _uplink(server, dev_eui, tts.url(_push_path(dev_eui)))
        assert _stored_push_url(server, dev_eui) == tts.url(_push_path(dev_eui))
        with server.admin() as admin:
            assert admin.post(f"/api/v1/badges/{dev_eui}/downlink", json=FIX_NOW).status_code == 202
            tts.answer_status = 403
            refused = admin.post(f"/api/v1/badges/{dev_eui}/downlink", json=FIX_NOW)
    assert refused.status_code == 502 and "HTTP 403" in refused.json()["detail"], refused.text
    assert "hunter2" not in refused.text and "internal" not in refused.text
    assert len(tts.on(_push_path(dev_eui))) == 2


@pytest.mark.parametrize("hosts", ["https://eu1.cloud.thethings.network", "eu1.cloud.thethings.network:443",
                                   "eu1.cloud.thethings.network/api", "user@tts.example.com"])
def test_the_cluster_list_takes_host_names_only(hosts: str) -> None:
    with pytest.raises(ValidationError, match="BADGETRACK_TTS_HOSTS"):
        Settings(BADGETRACK_TTS_HOSTS=hosts)  # type: ignore[call-arg]
    listed = Settings(BADGETRACK_TTS_HOSTS=" EU1.cloud.thethings.network. ,nam1.cloud.thethings.network")  # type: ignore[call-arg]
    assert listed.tts_hosts == ("eu1.cloud.thethings.network", "nam1.cloud.thethings.network")
