"""Audit entries for location reads; keys over the API and the CLI; facility CRUD; badge metadata."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx

from app.api.app import create_app
from tests.api.conftest import ADMIN_TOKEN, Deployment, make_settings
from tests.live_server import live_server

REPO = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------- audit

def test_track_and_position_reads_are_audited(api: Deployment) -> None:
    dev_eui = api.badges["a"][1]
    start = datetime.fromtimestamp(api.walk_start_s, UTC)
    end = start + timedelta(hours=1)
    key_id = api.key_ids["manager_a"]
    with api.client("manager_a") as client:
        track_params = {"start": start.isoformat(), "end": end.isoformat(), "format": "csv"}
        assert client.get(f"/api/v1/badges/{dev_eui.upper()}/track", params=track_params).status_code == 200
        assert client.get("/api/v1/positions", params={"bbox": "-47,-24,-46,-23"}).status_code == 200
        assert client.get(f"/api/v1/badges/{dev_eui}").status_code == 200
        listed = client.get("/api/v1/badges").json()
    with api.client("admin_a") as client:
        entries = client.get("/api/v1/audit", params={"key": key_id}).json()["items"]
    badge_reads = [e for e in entries if e["action"] == "badges"]
    assert {e["badge"] for e in badge_reads} == {dev_eui, None}
    assert next(e for e in badge_reads if e["badge"] is None)["detail"] == {"badges": len(listed)}
    assert all(e["facility_id"] == api.facility_a for e in badge_reads)
    track = next(e for e in entries if e["action"] == "track")
    assert track["badge"] == dev_eui and track["facility_id"] == api.facility_a
    assert datetime.fromisoformat(track["range_start"]) == start
    assert datetime.fromisoformat(track["range_end"]) == end
    assert track["detail"] == {"format": "csv", "smooth": False}
    assert abs(datetime.fromisoformat(track["at"]) - datetime.now(UTC)) < timedelta(minutes=5)
    positions = next(e for e in entries if e["action"] == "positions")
    assert positions["detail"]["bbox"] == [-47.0, -24.0, -46.0, -23.0]
    assert positions["detail"]["badges"] >= 1
    # Facility B's admin sees none of it; the operator sees it.
    with api.client("admin_b") as client:
        assert client.get("/api/v1/audit", params={"key": key_id}).json()["items"] == []
    with api.client("operator") as client:
        ids = {e["id"] for e in client.get("/api/v1/audit", params={"key": key_id}).json()["items"]}
        assert track["id"] in ids


def test_rejected_reads_are_not_audited_as_reads(api: Deployment) -> None:
    with api.client("manager_b") as client:
        assert client.get(f"/api/v1/badges/{api.badges['a'][0]}/track").status_code == 404
    with api.client("operator") as client:
        entries = client.get("/api/v1/audit", params={"key": api.key_ids["manager_b"], "action": "track"}).json()
    assert all(entry["badge"] != api.badges["a"][0] for entry in entries["items"])


def test_audit_pagination(api: Deployment) -> None:
    with api.client("manager_a") as client:
        for _ in range(3):
            client.get("/api/v1/positions")
    with api.client("admin_a") as client:
        first = client.get("/api/v1/audit", params={"limit": 2}).json()
        assert len(first["items"]) == 2 and first["next_cursor"] is not None
        second = client.get("/api/v1/audit", params={"limit": 2, "cursor": first["next_cursor"]}).json()
    assert max(e["id"] for e in second["items"]) < min(e["id"] for e in first["items"])


# ---------------------------------------------------------------- keys

def test_key_lifecycle_over_the_api(api: Deployment) -> None:
    with api.client("admin_a") as admin:
        created = admin.post("/api/v1/keys", json={"role": "manager", "name": "lifecycle"})
        assert created.status_code == 201
        key = created.json()
        token = key["token"]
        assert token.startswith(key["prefix"] + "_") and key["facility_id"] == api.facility_a
        with api.client(token=token) as client:
            assert client.get("/api/v1/badges").status_code == 200
        listed = admin.get("/api/v1/keys").json()
        entry = next(k for k in listed if k["id"] == key["id"])
        assert "token" not in entry and "secret_hash" not in entry and entry["last_used_at"] is not None
        assert all(token not in str(k) for k in listed)
        revoked = admin.delete(f"/api/v1/keys/{key['id']}")
        assert revoked.status_code == 200 and revoked.json()["revoked_at"] is not None
        with api.client(token=token) as client:
            assert client.get("/api/v1/badges").status_code == 401
        assert admin.delete(f"/api/v1/keys/{key['id']}").status_code == 200  # idempotent


def test_only_hashes_are_stored(api: Deployment) -> None:
    from sqlalchemy import select

    from app.db.models import ApiKey

    with api.client("admin_a") as admin:
        token = admin.post("/api/v1/keys", json={"role": "ingest", "name": "hash-check"}).json()["token"]
    with api.app.state.session_factory() as session:
        stored = [(k.secret_hash, k.prefix, k.name) for k in session.scalars(select(ApiKey))]
    assert all(token not in value for row in stored for value in row)
    assert all(len(secret_hash) == 64 for secret_hash, _, _ in stored)


def test_operator_manages_operator_keys(api: Deployment) -> None:
    with api.client("operator") as operator:
        created = operator.post("/api/v1/keys", json={"role": "operator", "name": "second operator"})
        assert created.status_code == 201 and created.json()["facility_id"] is None
        with api.client(token=created.json()["token"]) as client:
            assert client.post("/api/v1/facilities", json={"name": "by-second-operator"}).status_code == 201
        assert operator.delete(f"/api/v1/keys/{created.json()['id']}").status_code == 200
    with api.client("admin_a") as admin:  # an operator key is not "of" facility A
        assert admin.delete(f"/api/v1/keys/{created.json()['id']}").status_code == 404


def test_bootstrap_keys_are_idempotent_and_rotate(api: Deployment) -> None:
    """Restarting with the same tokens adds no keys; a changed token revokes the old one."""
    with api.client("operator") as operator:
        before = operator.get("/api/v1/keys").json()
    second = create_app(make_settings(api.database_url))
    with live_server(second) as base_url:
        with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {api.tokens['operator']}"}) as op:
            assert len(op.get("/api/v1/keys").json()) == len(before)
    rotated = create_app(make_settings(api.database_url, BADGETRACK_ADMIN_TOKEN="rotated-admin-secret"))
    try:
        with live_server(rotated) as base_url:
            old = httpx.get(f"{base_url}/api/v1/keys", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
            new = httpx.get(f"{base_url}/api/v1/keys", headers={"Authorization": "Bearer rotated-admin-secret"})
            assert old.status_code == 401 and new.status_code == 200
    finally:
        # Put the session's admin token back for the other tests.
        with live_server(create_app(make_settings(api.database_url))) as base_url:
            restored = httpx.get(f"{base_url}/api/v1/keys", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
            assert restored.status_code == 200


def _cli(api: Deployment, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "DATABASE_URL": api.database_url, "BADGETRACK_LOG_LEVEL": "WARNING"}
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "keys", *args], cwd=REPO, env=env, capture_output=True, text=True,
        timeout=120, check=False,
    )


def test_keys_cli_create_list_revoke(api: Deployment) -> None:
    created = _cli(api, "create", "--role", "manager", "--facility", "facility-b", "--name", "cli-made", "--quiet")
    assert created.returncode == 0, created.stderr
    token = created.stdout.strip()
    assert token.startswith("bt_")
    with api.client(token=token) as client:
        badges = client.get("/api/v1/badges").json()
        assert {b["facility_id"] for b in badges} == {api.facility_b}
    listed = _cli(api, "list", "--facility", "facility-b")
    assert listed.returncode == 0 and "cli-made" in listed.stdout and token not in listed.stdout
    line = next(row for row in listed.stdout.splitlines() if "cli-made" in row)
    key_id = line.split()[0]
    revoked = _cli(api, "revoke", key_id)
    assert revoked.returncode == 0, revoked.stderr
    # Revoked by another process: refused once this server's key cache lets the entry go (its TTL).
    deadline = time.monotonic() + api.settings.key_cache_ttl_s + 1.0
    with api.client(token=token) as client:
        while (status_code := client.get("/api/v1/badges").status_code) == 200 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert status_code == 401
    assert _cli(api, "create", "--role", "admin", "--facility", "no-such-place", "--name", "x").returncode == 2
    assert _cli(api, "create", "--role", "operator", "--facility", "facility-b", "--name", "x").returncode == 2
    assert _cli(api, "revoke", "999999").returncode == 2


# ---------------------------------------------------------------- facilities and badges

def test_facility_crud(api: Deployment) -> None:
    with api.client("operator") as operator:
        created = operator.post(
            "/api/v1/facilities",
            json={"name": "crud", "origin": {"lat": 10.5, "lon": -20.25}, "timezone": "Europe/Lisbon",
                  "accuracy_target_m": 7.5, "offline_timeout_s": 600, "retention_days": 30,
                  "applications": ["crud-app"]},
        )
        assert created.status_code == 201, created.text
        facility = created.json()
        assert facility["origin"] == {"lat": 10.5, "lon": -20.25} and facility["applications"] == ["crud-app"]
        facility_id = facility["id"]
        assert facility["no_motion_alert_s"] == 0  # off unless the facility asks for it
        changes = {"name": "crud-renamed", "retention_days": 45, "applications": ["crud-2", "crud-3"],
                   "no_motion_alert_s": 600}
        changed = operator.put(f"/api/v1/facilities/{facility_id}", json=changes)
        assert changed.status_code == 200
        got = operator.get(f"/api/v1/facilities/{facility_id}").json()
        assert got["name"] == "crud-renamed" and got["retention_days"] == 45 and got["no_motion_alert_s"] == 600
        for bad in (-1, 86401, "ten"):
            refused = operator.put(f"/api/v1/facilities/{facility_id}", json={"no_motion_alert_s": bad})
            assert refused.status_code == 422, (bad, refused.text)
        assert got["applications"] == ["crud-2", "crud-3"] and got["timezone"] == "Europe/Lisbon"
        moved = operator.put(f"/api/v1/facilities/{facility_id}", json={"origin": {"lat": 1, "lon": 2}})
        assert moved.status_code == 200  # no badge has filter state here, so the origin may move
        assert operator.delete(f"/api/v1/facilities/{facility_id}").status_code == 204
        assert operator.get(f"/api/v1/facilities/{facility_id}").status_code == 404
        # Its application ids are free again.
        again = operator.post("/api/v1/facilities", json={"name": "crud-again", "applications": ["crud-2"]})
        assert again.status_code == 201
        assert again.json()["retention_days"] == api.settings.retention_days


def test_facility_readable_by_its_own_admin_and_manager(api: Deployment) -> None:
    for who, facility_id in (("admin_a", api.facility_a), ("manager_b", api.facility_b)):
        with api.client(who) as client:
            response = client.get(f"/api/v1/facilities/{facility_id}")
            assert response.status_code == 200 and response.json()["badges"] >= 2


def test_badge_detail_and_metadata(api: Deployment) -> None:
    dev_eui = api.badges["b"][1]
    with api.client("admin_b") as admin:
        badge = admin.get(f"/api/v1/badges/{dev_eui.upper()}").json()
        assert badge["dev_eui"] == dev_eui and badge["facility_id"] == api.facility_b
        position = badge["position"]
        assert position and abs(position["lat"] - (-22.9068)) < 0.02 and position["accuracy_m"] > 0
        assert badge["battery_pct"] is not None and badge["firmware"] is not None
        assert badge["last_uplink_at"] and badge["last_fix_at"]
        health = badge["filter"]
        assert health is not None and health["steps"] > 0 and health["fixes_used"] > 0
        assert health["step_constant_k"] is not None and health["gyro_bias_deg_s"] is not None
        assert 0.4 <= health["hacc_scale"] <= 3.0  # learnt from the badge's fixes (docs/fusion.md)
        assert 0.4 <= health["hacc_scale_learnt"] <= 3.0 and 0.0 <= health["hacc_scale_evidence"] <= 1.0
        updated = admin.put(f"/api/v1/badges/{dev_eui}", json={"display_name": "Dock 3", "wearer": "shift B"})
        assert updated.status_code == 200 and updated.json()["display_name"] == "Dock 3"
        assert admin.put(f"/api/v1/badges/{dev_eui}", json={"active": False}).json()["wearer"] == "shift B"
        inactive = admin.get("/api/v1/badges", params={"active": "false"}).json()
        assert [b["dev_eui"] for b in inactive] == [dev_eui]
        assert admin.put(f"/api/v1/badges/{dev_eui}", json={"active": True}).status_code == 200
    with api.client("manager_b") as manager:
        assert manager.put(f"/api/v1/badges/{dev_eui}", json={"wearer": "x"}).status_code == 403


def test_uplinks_show_decode_errors_and_paginate(api: Deployment) -> None:
    with api.client("admin_a") as admin:
        errors = admin.get("/api/v1/uplinks", params={"status": "decode_error"}).json()["items"]
        assert len(errors) == 1
        broken = errors[0]
        assert broken["payload_hex"] == "ff00" and broken["error"] and broken["badge"] == api.badges["a"][0]
        page = admin.get("/api/v1/uplinks", params={"limit": 5, "badge": api.badges["a"][1]}).json()
        assert len(page["items"]) == 5 and page["next_cursor"] is not None
        nxt = admin.get("/api/v1/uplinks", params={"limit": 5, "badge": api.badges["a"][1],
                                                   "cursor": page["next_cursor"]}).json()
        assert max(u["id"] for u in nxt["items"]) < min(u["id"] for u in page["items"])
        assert {u["status"] for u in page["items"]} == {"processed"} and all(u["t0"] for u in page["items"])
