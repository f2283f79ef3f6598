"""Device squatting: a facility's ingest key presents a DevEUI first, with its own application, and
the device's owner (the facility its application is mapped to) sends it later. Over real HTTP
(both networks' webhooks) and the real MQTT broker (both networks' topics), on both databases:
the owner's uplinks are a 409 conflict archived in the owner's facility (GET /uplinks), the
squatter's badge gets nothing of them (no uplink, no alert, no battery), and the other way round
the squatter's uplinks of the owner's badge are conflicts archived on the squatter's side.
"""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import httpx
from sqlalchemy import select

from app.db.engine import make_engine, make_session_factory
from app.db.models import Alert, Badge, Facility
from app.db.models import Uplink as UplinkRow
from app.pipeline.facilities import get_or_create_facility
from app.pipeline.ingest import Pipeline
from app.receive.mqtt import MqttIngestService
from app.settings import Settings
from fusion.uplink import Segment, Uplink
from ingest.chirpstack import chirpstack_up_body
from ingest.codec import encode_uplink
from ingest.messages import NetworkUplink
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import Server
from tests.mqtt.broker import broker_options, forget_session, publish, unique

TTN = "/api/v1/ingest/ttn"
CHIRPSTACK = "/api/v1/ingest/chirpstack"


def _payload(*, panic: bool = False, ago_s: int = 60) -> bytes:
    return encode_uplink(Uplink(t0=int(time.time()) - ago_s, segments=(Segment(12, 6.3, 7.25, 3.5),), panic=panic))


@dataclass
class Tenants:
    owner_id: int
    squatter_id: int
    owner_app: str
    squatter_app: str
    squatter_ingest: str  # an ingest key of the squatter's facility
    owner_admin: str
    squatter_admin: str


def _tenants(server: Server) -> Tenants:
    owner_app, squatter_app = unique("owner-app"), unique("squatter-app")
    with server.client(server.operator_token) as operator:
        owner = operator.post("/api/v1/facilities", json={"name": unique("owner"), "applications": [owner_app]})
        squatter = operator.post("/api/v1/facilities", json={"name": unique("squatter")})
        assert owner.status_code == 201 and squatter.status_code == 201, (owner.text, squatter.text)
        owner_id, squatter_id = owner.json()["id"], squatter.json()["id"]

        def key(role: str, facility_id: int) -> str:
            created = operator.post("/api/v1/keys", json={"role": role, "name": role, "facility_id": facility_id})
            assert created.status_code == 201, created.text
            return str(created.json()["token"])

        return Tenants(owner_id, squatter_id, owner_app, squatter_app, key("ingest", squatter_id),
                       key("admin", owner_id), key("admin", squatter_id))


def _ttn(dev_eui: str, application_id: str, f_cnt: int, payload: bytes) -> dict[str, Any]:
    return ttn_uplink_body(dev_eui=dev_eui, f_cnt=f_cnt, payload=payload, received_at=datetime.now(UTC),
                           application_id=application_id)


def _chirpstack(dev_eui: str, application_id: str, f_cnt: int, payload: bytes) -> dict[str, Any]:
    return chirpstack_up_body(dev_eui=dev_eui, f_cnt=f_cnt, payload=payload, received_at=datetime.now(UTC),
                              application_id=application_id)


def _uplinks(client: httpx.Client, dev_eui: str, **params: Any) -> list[dict[str, Any]]:
    response = client.get("/api/v1/uplinks", params={"badge": dev_eui, **params})
    assert response.status_code == 200, response.text
    return list(response.json()["items"])


def test_the_mapped_owner_of_a_squatted_devui_is_a_conflict_never_a_merge(server: Server) -> None:
    tenants = _tenants(server)
    for path, body in ((TTN, _ttn), (CHIRPSTACK, _chirpstack)):
        dev_eui = secrets.token_hex(8)
        params = {"event": "up"} if path == CHIRPSTACK else {}
        with server.client(tenants.squatter_ingest) as squatter:  # first seen, with its own application
            first = squatter.post(path, params=params, json=body(dev_eui, tenants.squatter_app, 1, _payload(ago_s=120)))
            assert first.json()["status"] == "processed", first.text
        with server.client(server.operator_token) as operator:
            squatted = operator.get(f"/api/v1/badges/{dev_eui}").json()
        assert squatted["facility_id"] == tenants.squatter_id
        owners_panic = body(dev_eui, tenants.owner_app, 2, _payload(panic=True))
        with server.ingest() as deployment:  # the owner's network server, through the deployment's key
            refused = deployment.post(path, params=params, json=owners_panic)
            assert refused.status_code == 409, refused.text
            assert "another facility" in refused.json()["detail"] and "conflict" in refused.json()["detail"]
            assert deployment.post(path, params=params, json=owners_panic).status_code == 409  # a retry: kept once
        with server.client(tenants.owner_admin) as owner_admin:
            (conflict,) = _uplinks(owner_admin, dev_eui)
            assert conflict["status"] == "conflict" and conflict["facility_id"] == tenants.owner_id
            assert conflict["badge"] == dev_eui and "another facility" in conflict["error"]
            assert _uplinks(owner_admin, dev_eui, status="conflict") == [conflict]
            assert owner_admin.get(f"/api/v1/badges/{dev_eui}").status_code == 404  # no badge of it was made
        with server.client(tenants.squatter_admin) as squatter_admin:
            assert [item["status"] for item in _uplinks(squatter_admin, dev_eui)] == ["processed"]
            assert squatter_admin.get("/api/v1/alerts", params={"badge": dev_eui}).json()["items"] == []
            assert squatter_admin.get(f"/api/v1/badges/{dev_eui}").json()["last_uplink_at"] == \
                squatted["last_uplink_at"]
        with server.client(server.operator_token) as operator:  # the operator sees both sides
            statuses = sorted(item["status"] for item in _uplinks(operator, dev_eui))
            assert statuses == ["conflict", "processed"]
        # Resolved: an operator (only) deletes the squatter's badge; the owner's next uplink creates
        # it in the owner's facility, and the archived conflict stays.
        with server.client(tenants.squatter_admin) as squatter_admin:
            assert squatter_admin.delete(f"/api/v1/badges/{dev_eui}").status_code == 403
        with server.client(server.operator_token) as operator:
            assert operator.delete(f"/api/v1/badges/{dev_eui}").status_code == 204
            assert operator.delete(f"/api/v1/badges/{dev_eui}").status_code == 404
        with server.ingest() as deployment:
            owned = deployment.post(path, params=params, json=body(dev_eui, tenants.owner_app, 3, _payload()))
            assert owned.status_code == 200 and owned.json()["status"] == "processed", owned.text
        with server.client(tenants.owner_admin) as owner_admin:
            assert owner_admin.get(f"/api/v1/badges/{dev_eui}").json()["facility_id"] == tenants.owner_id
            assert sorted(item["status"] for item in _uplinks(owner_admin, dev_eui)) == ["conflict", "processed"]
        with server.client(tenants.squatter_admin) as squatter_admin:
            assert _uplinks(squatter_admin, dev_eui) == []


def test_a_facility_key_presenting_another_facilitys_badge_is_a_conflict_on_its_side(server: Server) -> None:
    tenants = _tenants(server)
    dev_eui = secrets.token_hex(8)
    with server.ingest() as deployment:
        owned = deployment.post(CHIRPSTACK, params={"event": "up"},
                                json=_chirpstack(dev_eui, tenants.owner_app, 1, _payload(ago_s=120)))
        assert owned.json()["status"] == "processed", owned.text
    with server.client(tenants.squatter_ingest) as squatter:
        for f_cnt, (network, path, body) in enumerate((("chirpstack", CHIRPSTACK, _chirpstack), ("ttn", TTN, _ttn)), 2):
            params = {"event": "up"} if network == "chirpstack" else {}
            headers = {"X-Downlink-Push": "https://eu1.cloud.thethings.network/api/v3/as/applications/x/webhooks/y"
                                          "/devices/z/down/push", "X-Downlink-Apikey": "NNSXS.SQUATTER"}
            refused = squatter.post(path, params=params, json=body(dev_eui, tenants.squatter_app, f_cnt, _payload()),
                                    headers=headers)
            assert refused.status_code == 409, (network, refused.text)
        battery = squatter.post(CHIRPSTACK, params={"event": "status"}, json={
            "deviceInfo": {"applicationId": tenants.squatter_app, "devEui": dev_eui, "deviceName": "x"},
            "time": datetime.now(UTC).isoformat(), "batteryLevel": 3})
        assert battery.status_code == 409, battery.text
    with server.client(tenants.squatter_admin) as squatter_admin:
        conflicts = _uplinks(squatter_admin, dev_eui)
        assert {(item["status"], item["facility_id"]) for item in conflicts} == {("conflict", tenants.squatter_id)}
        assert len(conflicts) == 2
        assert squatter_admin.get(f"/api/v1/badges/{dev_eui}").status_code == 404
    with server.app.state.session_factory() as session:
        badge = session.scalars(select(Badge).where(Badge.dev_eui == dev_eui)).one()
        assert badge.facility_id == tenants.owner_id and badge.battery_pct is None
        assert badge.downlink_push_url is None and badge.application_id == tenants.owner_app
        assert len(session.scalars(select(UplinkRow).where(UplinkRow.badge_id == badge.id)).all()) == 1


def _mqtt_messages(dev_eui: str, application_id: str, payload: bytes) -> Iterator[tuple[str, bytes]]:
    chirpstack = _chirpstack(dev_eui, application_id, 7, payload)
    yield f"application/{application_id}/device/{dev_eui}/event/up", json.dumps(chirpstack).encode()
    ttn = _ttn(dev_eui, application_id, 8, payload)
    device_id = ttn["end_device_ids"]["device_id"]
    yield f"v3/{application_id}@ttn/devices/{device_id}/up", json.dumps(ttn).encode()


def test_mqtt_uplinks_of_a_squatted_deveui_are_archived_as_conflicts(database_url: str) -> None:
    """Both networks over the broker (no ingest key: the deployment's integration), the owner's
    application mapped by BADGETRACK_APPLICATIONS."""
    owner_app = unique("owner-app")
    settings = Settings(DATABASE_URL=database_url, BADGETRACK_APPLICATIONS=f"{owner_app}=Owner",
                        BADGETRACK_ORIGIN="-27.6008,-48.5187")  # type: ignore[call-arg]
    engine = make_engine(database_url)
    factory = make_session_factory(engine)
    pipeline = Pipeline(factory, settings)
    dev_eui = secrets.token_hex(8)
    try:
        with factory() as session, session.begin():
            squatter_id = get_or_create_facility(session, "Squatter", settings).id
        first = NetworkUplink(network="ttn", dev_eui=dev_eui, application_id="squatter-app", f_cnt=1, f_port=1,
                              payload=_payload(ago_s=120), received_at=datetime.now(UTC), raw={"squat": True})
        assert pipeline.ingest(first, key_facility_id=squatter_id).status == "processed"
        options = broker_options(client_id=unique("ownership"))
        service = MqttIngestService(pipeline, options, [f"application/{owner_app}/#", f"v3/{owner_app}@ttn/#"])
        service.start()
        try:
            assert service.wait_subscribed(10.0)
            publish(options, list(_mqtt_messages(dev_eui, owner_app, _payload(panic=True))))
            deadline = time.monotonic() + 20.0
            while service.counters()["processed"] < 2:
                assert time.monotonic() < deadline, service.counters()
                time.sleep(0.05)
        finally:
            service.stop()
            forget_session(options)
        assert service.stats.statuses == {"conflict": 2}
        with factory() as session:
            badge = session.scalars(select(Badge).where(Badge.dev_eui == dev_eui)).one()
            assert badge.facility_id == squatter_id
            rows = session.scalars(select(UplinkRow).where(UplinkRow.dev_eui == dev_eui)).all()
            owner_id = session.scalars(select(Facility.id).where(Facility.name == "Owner")).one()
            assert sorted(row.network for row in rows) == ["chirpstack", "ttn"]
            assert {(row.status, row.badge_id, row.facility_id) for row in rows} == {("conflict", None, owner_id)}
            assert session.scalars(select(UplinkRow).where(UplinkRow.badge_id == badge.id)).all()[0].raw == \
                {"squat": True}
            assert session.scalars(select(Alert).where(Alert.badge_id == badge.id)).all() == []
    finally:
        engine.dispose()
