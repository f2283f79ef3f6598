"""Tenancy on the write side and what reads disclose, over real HTTP on both databases: which
ingest keys span facilities, what key listings show of secrets, and the audit of every read that
returns a location (alerts, raw uplinks, badges written)."""

from __future__ import annotations

import re
import time
from datetime import UTC, datetime
from typing import Any

import httpx
from sqlalchemy import select, update

from app.api.app import create_app
from app.db.models import ApiKey, Badge, Uplink
from fusion.uplink import Segment
from fusion.uplink import Uplink as BadgeUplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.api.conftest import ADMIN_TOKEN, INGEST_TOKEN, OPERATOR_TOKEN, Deployment, create_key, make_settings
from tests.live_server import live_server

TTN = "/api/v1/ingest/ttn"


def _body(dev_eui: str, application_id: str, f_cnt: int) -> dict[str, Any]:
    payload = encode_uplink(BadgeUplink(t0=int(time.time()) - 60, segments=(Segment(12, 6.3, 7.25, 3.5),)))
    return ttn_uplink_body(dev_eui=dev_eui, f_cnt=f_cnt, payload=payload, received_at=datetime.now(UTC),
                           application_id=application_id)


def _badge_row(api: Deployment, dev_eui: str) -> Badge | None:
    with api.app.state.session_factory() as session:
        return session.scalars(select(Badge).where(Badge.dev_eui == dev_eui)).one_or_none()


# ---------------------------------------------------------------- item 3: who may span facilities

def test_an_ingest_key_made_by_the_default_facilitys_admin_feeds_only_that_facility(api: Deployment) -> None:
    with api.client("admin_a") as admin_a:  # the default facility's admin
        _, token = create_key(admin_a, "ingest", "minted by the default admin")
    victim = api.badges["b"][1]
    before = _badge_row(api, victim)
    assert before is not None
    push = {"X-Downlink-Push": "https://eu1.cloud.thethings.network/api/v3/as/applications/x/webhooks/y"
                               "/devices/z/down/push", "X-Downlink-Apikey": "NNSXS.ATTACKER"}
    stranger, own = "a3000000000000a1", "a3000000000000a2"
    with api.client(token=token) as minted:
        refused = minted.post(TTN, json=_body(victim, "app-b", 90001), headers=push)
        assert refused.status_code == 403, refused.text
        assert minted.post(TTN, json=_body(stranger, "app-b", 1)).status_code == 403
        assert minted.post(TTN, json=_body(own, "unmapped-app-of-a", 1)).json()["status"] == "processed"
    after = _badge_row(api, victim)
    assert after is not None and after.downlink_push_url == before.downlink_push_url
    assert after.last_uplink_at == before.last_uplink_at
    assert _badge_row(api, stranger) is None
    own_row = _badge_row(api, own)
    assert own_row is not None and own_row.facility_id == api.facility_a
    with api.app.state.session_factory() as session:
        assert session.scalars(select(Uplink).where(Uplink.f_cnt == 90001)).all() == []


def test_the_deployments_ingest_keys_route_by_application_mapping(api: Deployment) -> None:
    with api.client("operator") as operator:
        created = operator.post("/api/v1/keys", json={"role": "ingest", "name": "deployment integration"})
        assert created.status_code == 201, created.text
        assert created.json()["facility_id"] is None
        for token, dev_eui in ((created.json()["token"], "b3000000000000b1"), (INGEST_TOKEN, "b3000000000000b2")):
            with api.client(token=token) as ingest:
                assert ingest.post(TTN, json=_body(dev_eui, "app-b", 1)).json()["status"] == "processed"
            assert operator.get(f"/api/v1/badges/{dev_eui}").json()["facility_id"] == api.facility_b
    with api.client("admin_a") as admin_a:  # a facility's admin cannot make a deployment key
        minted = admin_a.post("/api/v1/keys", json={"role": "ingest", "name": "x"})
        assert minted.json()["facility_id"] == api.facility_a


def test_a_bootstrap_ingest_key_stored_with_the_default_facility_becomes_the_deployments(api: Deployment) -> None:
    """The row an earlier version stored (facility = the default one) is re-marked at startup."""
    with api.app.state.session_factory() as session:
        session.execute(update(ApiKey).where(ApiKey.name == "bootstrap:ingest").values(facility_id=api.facility_a))
        session.commit()
    with live_server(create_app(make_settings(api.database_url))) as base_url:
        with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {INGEST_TOKEN}"}) as ingest:
            assert ingest.post(TTN, json=_body("b3000000000000b3", "app-b", 1)).json()["status"] == "processed"
    with api.app.state.session_factory() as session:
        row = session.scalars(select(ApiKey).where(ApiKey.name == "bootstrap:ingest",
                                                   ApiKey.revoked_at.is_(None))).one()
        assert row.facility_id is None
    assert (badge := _badge_row(api, "b3000000000000b3")) is not None and badge.facility_id == api.facility_b


# ---------------------------------------------------------------- item 10: prefixes

def test_key_listings_show_a_prefix_of_generated_keys_only(api: Deployment) -> None:
    with api.client("operator") as operator:
        keys = operator.get("/api/v1/keys").json()
    bootstrap = [key for key in keys if key["name"].startswith("bootstrap:")]
    assert {key["role"] for key in bootstrap} == {"operator", "admin", "ingest"}
    assert all(key["prefix"] is None for key in bootstrap), bootstrap
    generated = [key for key in keys if not key["name"].startswith("bootstrap:")]
    assert generated and all(re.fullmatch(r"bt_[0-9a-f]{8}", key["prefix"]) for key in generated)
    for secret in (OPERATOR_TOKEN, ADMIN_TOKEN, INGEST_TOKEN):
        assert all(secret[:4] not in str(key["prefix"]) for key in keys)
    with api.app.state.session_factory() as session:
        stored = session.scalars(select(ApiKey.prefix).where(ApiKey.name.startswith("bootstrap:"))).all()
    assert set(stored) == {""}


# ---------------------------------------------------------------- item 11: audit of location reads

def _audit(api: Deployment, key: str, action: str) -> list[dict[str, Any]]:
    with api.client("operator") as operator:
        return list(operator.get("/api/v1/audit", params={"key": api.key_ids[key], "action": action})
                    .json()["items"])


def test_alert_and_uplink_reads_are_audited(api: Deployment) -> None:
    with api.client("manager_a") as manager:
        alerts = manager.get("/api/v1/alerts").json()["items"]
    assert alerts and any((alert["details"] or {}).get("lat") is not None for alert in alerts)
    entry = _audit(api, "manager_a", "alerts")[0]  # newest first
    assert entry["facility_id"] == api.facility_a and entry["detail"]["alerts"] == len(alerts)
    with api.client("admin_b") as admin:
        uplinks = admin.get("/api/v1/uplinks", params={"limit": 5}).json()["items"]
    assert uplinks
    entry = _audit(api, "admin_b", "uplinks")[0]
    assert entry["facility_id"] == api.facility_b and entry["detail"]["uplinks"] == len(uplinks)


def test_writes_that_answer_a_location_are_audited(api: Deployment) -> None:
    dev_eui = api.badges["b"][0]
    with api.client("admin_b") as admin:
        alert = admin.get("/api/v1/alerts", params={"acknowledged": False, "limit": 1}).json()["items"][0]
        acknowledged = admin.post(f"/api/v1/alerts/{alert['id']}/ack")
        assert acknowledged.status_code == 200, acknowledged.text
        assert admin.put(f"/api/v1/badges/{dev_eui}", json={"wearer": "W. Audited"}).status_code == 200
    reads = [entry for entry in _audit(api, "admin_b", "alerts")
             if (entry["detail"] or {}).get("alert_id") == alert["id"]]
    assert [(entry["badge"], entry["facility_id"]) for entry in reads] == [(alert["badge"], api.facility_b)]
    assert dev_eui in {entry["badge"] for entry in _audit(api, "admin_b", "badges")}
