"""Alerts end to end on the real server: a simulated walk (``fusion.simulator``) posted through
the The Things Stack webhook crosses a restricted zone; a real WebSocket client of the facility
receives the ``geofence_enter`` alert, ``GET /alerts`` lists it, the wearer's badge gets the
0x04 downlink (code 1) at a real HTTP receiver standing in for the TTS push endpoint, and the
other facility's client receives nothing. The offline checker of ``serve`` raises and re-arms."""

from __future__ import annotations

import asyncio
import dataclasses
import tempfile
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.api.app import create_app
from fusion.geodesy import LocalFrame
from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.alert_walks import box, straight_walk
from tests.api.conftest import ORIGIN_A, make_settings
from tests.api.test_live import TTN, LiveDeployment, Stream, _connect, _eui, _setup_facilities
from tests.conftest import BACKENDS, backend_database
from tests.http_recorder import Recorder
from tests.live_server import live_server
from tests.mqtt.stand_in import LOOPBACK_PUSH, pushed_downlinks, tts_push_endpoint

FRAME_A = LocalFrame(*ORIGIN_A)


def push_url(receiver: Recorder, dev: str) -> str:
    """The TTS push endpoint of ``dev``, at the loopback receiver standing in for TTS."""
    return receiver.url(f"/api/v3/as/applications/app-a/webhooks/bt/devices/{dev}/down/push")


def pushed_payloads(receiver: Recorder, command: int) -> list[bytes]:
    """The fPort-2 payloads pushed so far that start with protocol ``command`` (0x04: alert the
    wearer; 0x02: GNSS fix requests, which these walks may also trigger, app/pipeline/gnss_on_demand.py)."""
    downlinks = pushed_downlinks(receiver)
    assert all(d.f_port == 2 and d.api_key == "tts-key" for d in downlinks), downlinks
    return [d.payload for d in downlinks if d.payload[:1] == bytes((command,))]


@pytest.fixture(scope="module", params=BACKENDS)
def deployment(request: pytest.FixtureRequest) -> Iterator[LiveDeployment]:
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-alerts-") as tmp:
        with backend_database(request.param, Path(tmp)) as database_url:
            upgrade(database_url)
            settings = make_settings(database_url, BADGETRACK_OFFLINE_CHECK_INTERVAL_S=0.2, **LOOPBACK_PUSH)
            app = create_app(settings)
            with live_server(app) as base_url:
                facility_a, facility_b, tokens = _setup_facilities(base_url, app)
                yield LiveDeployment(base_url, app, settings, database_url, facility_a, facility_b, tokens)


def test_a_walk_into_a_restricted_zone_alerts_socket_api_and_wearer(deployment: LiveDeployment) -> None:
    dev = _eui("c1")
    with httpx.Client(base_url=deployment.base_url, timeout=30,
                      headers={"Authorization": f"Bearer {deployment.tokens['admin_a']}"}) as admin:
        created = admin.post("/api/v1/geofences", json={
            "name": "crane swing", "kind": "restricted", "geometry": box(FRAME_A, (60.0, 120.0), (-30.0, 30.0))})
        assert created.status_code == 201, created.text
        fence_id = created.json()["id"]
    duration_s = 300.0
    start_s = int(time.time() - duration_s - 120)
    walk = straight_walk(FRAME_A, start=(0.0, 0.0), legs=[(200.0, 0.0)], seed=3, start_time_s=start_s,
                         duration_s=duration_s)

    with tts_push_endpoint() as receiver:
        headers = {"Authorization": f"Bearer {deployment.tokens['ingest_a']}",
                   "X-Downlink-Push": push_url(receiver, dev), "X-Downlink-Apikey": "tts-key"}
        bodies = [ttn_uplink_body(dev_eui=dev, f_cnt=i, payload=encode_uplink(u), application_id="app-a",
                                  received_at=datetime.fromtimestamp(u.end_s + 1.5, UTC))
                  for i, u in enumerate(walk.uplinks)]

        async def run() -> tuple[dict[str, Any], dict[str, Any], Stream]:
            async with _connect(deployment.ws_url, deployment.tokens["manager_a"]) as own, \
                    _connect(deployment.ws_url, deployment.tokens["manager_b"]) as other_connection:
                alerts_a, other = Stream(own), Stream(other_connection)
                await alerts_a.request({"subscribe": {"types": ["alert"]}}, "subscribed")
                async with httpx.AsyncClient(base_url=deployment.base_url, headers=headers, timeout=30) as client:
                    for body in bodies:
                        response = await client.post(TTN, json=body)
                        assert response.status_code == 200 and response.json()["status"] == "processed"
                enter = await alerts_a.until(lambda m: m.get("alert_type") == "geofence_enter")
                leave = await alerts_a.until(lambda m: m.get("alert_type") == "geofence_exit")
                await other.request({"ping": "done"}, "pong")
                return enter, leave, other

        enter, leave, other = asyncio.run(run())
        assert enter["type"] == "alert" and enter["badge"] == dev and enter["geofence"] == fence_id
        assert enter["facility_id"] == deployment.facility_a and enter["details"]["alarm"] is True
        assert leave["details"]["alarm"] is False and leave["id"] > enter["id"]
        assert [m for m in other.received if m["type"] == "alert"] == []

        with httpx.Client(base_url=deployment.base_url, timeout=30,
                          headers={"Authorization": f"Bearer {deployment.tokens['manager_a']}"}) as manager:
            listed = manager.get("/api/v1/alerts", params={"badge": dev}).json()["items"]
        assert [a["type"] for a in listed] == ["geofence_exit", "geofence_enter"]
        api_enter = listed[1]
        assert {k: v for k, v in enter.items() if k not in ("type", "alert_type")} == \
            {k: v for k, v in api_enter.items() if k != "type"}

        deadline = time.monotonic() + 30
        while not pushed_payloads(receiver, 0x04) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # nothing else may follow (the all-clear exit sends no downlink)
        assert pushed_payloads(receiver, 0x04) == [b"\x04\x01"], receiver.requests
        assert all(r.path.endswith(f"/devices/{dev}/down/push") for r in receiver.requests)


def test_the_serve_offline_checker_raises_once_and_rearms(deployment: LiveDeployment) -> None:
    """A badge heard 20 minutes ago (timeout 900 s) is reported by the running checker, once."""
    dev = _eui("c2")
    walk = straight_walk(FRAME_A, start=(0.0, 0.0), legs=[(20.0, 0.0)], seed=4,
                         start_time_s=int(time.time() - 1300), duration_s=60.0)
    headers = {"Authorization": f"Bearer {deployment.tokens['ingest_a']}"}
    manager = httpx.Client(base_url=deployment.base_url, timeout=30,
                           headers={"Authorization": f"Bearer {deployment.tokens['manager_a']}"})

    def offline() -> list[dict[str, Any]]:
        return manager.get("/api/v1/alerts", params={"badge": dev, "type": "offline"}).json()["items"]

    with httpx.Client(base_url=deployment.base_url, headers=headers, timeout=30) as ingest, manager:
        for i, uplink in enumerate(walk.uplinks):
            body = ttn_uplink_body(dev_eui=dev, f_cnt=i, payload=encode_uplink(uplink), application_id="app-a",
                                   received_at=datetime.fromtimestamp(uplink.end_s + 1.5, UTC))
            assert ingest.post(TTN, json=body).status_code == 200
        deadline = time.monotonic() + 60
        while not offline() and time.monotonic() < deadline:
            time.sleep(0.1)
        first = offline()
        assert len(first) == 1
        # Due 900 s after the reception of one of the walk's uplinks (the checker may tick between
        # two posts; a message already overdue on arrival does not re-arm it).
        dues = {datetime.fromtimestamp(u.end_s + 1.5 + 900, UTC) for u in walk.uplinks}
        assert datetime.fromisoformat(first[0]["time"]) in dues
        time.sleep(1.0)  # several more ticks
        assert len(offline()) == 1
        # The next uplink (received now) re-arms: back_online, and no offline until 900 s from now.
        fresh = straight_walk(FRAME_A, start=(20.0, 0.0), legs=[(30.0, 0.0)], seed=5,
                              start_time_s=int(time.time() - 40), duration_s=30.0).uplinks[0]
        body = ttn_uplink_body(dev_eui=dev, f_cnt=100, payload=encode_uplink(fresh), application_id="app-a",
                               received_at=datetime.now(UTC))
        assert ingest.post(TTN, json=body).status_code == 200
        back = manager.get("/api/v1/alerts", params={"badge": dev, "type": "back_online"}).json()["items"]
        assert len(back) == 1
        time.sleep(1.0)
        assert len(offline()) == 1


def test_a_panic_acknowledged_tells_the_wearer_once(deployment: LiveDeployment) -> None:
    """A panic raised by the real ingest is acknowledged by an admin: recorded once (a second
    acknowledgement is 409, a manager's 403, another facility's 404), listed as acknowledged,
    and the wearer's badge gets command 0x04 code 4 at its (stand-in) TTS push endpoint; a badge
    without a downlink route is acknowledged too, with the reason the wearer was not told."""
    dev, unreachable = _eui("c3"), _eui("c4")
    t0 = int(time.time()) - 60
    panic = encode_uplink(Uplink(t0=t0, segments=(Segment(0, 10.0, 0.0, 0.0),), panic=True))
    tokens = deployment.tokens

    def client(who: str, **headers: str) -> httpx.Client:
        return httpx.Client(base_url=deployment.base_url, timeout=30,
                            headers={"Authorization": f"Bearer {tokens[who]}", **headers})

    def panic_alert(admin: httpx.Client, badge: str, **params: Any) -> list[dict[str, Any]]:
        response = admin.get("/api/v1/alerts", params={"badge": badge, "type": "panic", **params})
        assert response.status_code == 200, response.text
        return list(response.json()["items"])

    with tts_push_endpoint() as receiver:
        push_headers = {"X-Downlink-Push": push_url(receiver, dev), "X-Downlink-Apikey": "tts-key"}
        with client("ingest_a", **push_headers) as ingest:
            body = ttn_uplink_body(dev_eui=dev, f_cnt=1, payload=panic, application_id="app-a",
                                   received_at=datetime.fromtimestamp(t0 + 11, UTC))
            assert ingest.post(TTN, json=body).status_code < 300
        with client("ingest_a") as ingest:
            body = ttn_uplink_body(dev_eui=unreachable, f_cnt=1, payload=panic, application_id="app-a",
                                   received_at=datetime.fromtimestamp(t0 + 11, UTC))
            assert ingest.post(TTN, json=body).status_code < 300
        with client("admin_a") as admin, client("manager_a") as manager, client("manager_b") as other:
            (alert,) = panic_alert(admin, dev, acknowledged="false")
            assert alert["acknowledged_at"] is None and alert["acknowledged_by"] is None
            ack = f"/api/v1/alerts/{alert['id']}/ack"
            assert manager.post(ack).status_code == 403
            assert other.post(ack).status_code in (403, 404)  # a manager of B: not even told it exists
            first = admin.post(ack)
            assert first.status_code == 200, first.text
            taken = first.json()
            assert taken["id"] == alert["id"] and taken["wearer_notified"] is True and taken["wearer_error"] is None
            assert taken["acknowledged_at"] is not None and isinstance(taken["acknowledged_by"], int)
            second = admin.post(ack)
            assert second.status_code == 409 and "already acknowledged" in second.json()["detail"]
            assert panic_alert(admin, dev, acknowledged="false") == []
            (listed,) = panic_alert(admin, dev, acknowledged="true")
            assert listed["acknowledged_at"] == taken["acknowledged_at"]

            (lost,) = panic_alert(admin, unreachable)
            silent = admin.post(f"/api/v1/alerts/{lost['id']}/ack").json()
            assert silent["wearer_notified"] is False and silent["wearer_error"]
            assert admin.post("/api/v1/alerts/999999999/ack").status_code == 404
            assert admin.post("/api/v1/alerts/0/ack").status_code == 422

        deadline = time.monotonic() + 30
        while not pushed_payloads(receiver, 0x04) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # the second acknowledgement sent nothing
        assert pushed_payloads(receiver, 0x04) == [b"\x04\x04"], receiver.requests


def test_a_chirpstack_battery_report_raises_low_battery_on_the_socket(deployment: LiveDeployment) -> None:
    """ChirpStack's ``status`` event (DevStatusAns) through the real HTTP integration route: the
    badge's battery below the threshold reaches the facility's WebSocket client as an alert."""
    dev = _eui("c4")
    uplink = Uplink(t0=int(time.time() - 40), segments=(Segment(0, 30.0, 0.0, 0.0),))
    headers = {"Authorization": f"Bearer {deployment.tokens['ingest_a']}"}
    body = ttn_uplink_body(dev_eui=dev, f_cnt=1, payload=encode_uplink(uplink), application_id="app-a",
                           received_at=datetime.now(UTC))
    status = {"time": datetime.now(UTC).isoformat().replace("+00:00", "Z"), "margin": 7,
              "externalPowerSource": False, "batteryLevelUnavailable": False, "batteryLevel": 9.4,
              "deviceInfo": {"devEui": dev, "applicationId": "app-a", "deviceName": "badge c4"}}

    async def run() -> dict[str, Any]:
        async with _connect(deployment.ws_url, deployment.tokens["manager_a"]) as own:
            stream = Stream(own)
            await stream.request({"subscribe": {"badges": [dev], "types": ["alert"]}}, "subscribed")
            async with httpx.AsyncClient(base_url=deployment.base_url, headers=headers, timeout=30) as client:
                assert (await client.post(TTN, json=body)).status_code == 200
                response = await client.post("/api/v1/ingest/chirpstack", params={"event": "status"}, json=status)
                assert response.status_code == 200 and response.json()["status"] == "event", response.text
            return await stream.until(lambda m: m.get("alert_type") == "low_battery")

    alert = asyncio.run(run())
    assert alert["badge"] == dev and alert["details"] == {"battery_pct": 9, "threshold_pct": 20, "source": "network"}
    with httpx.Client(base_url=deployment.base_url, timeout=30,
                      headers={"Authorization": f"Bearer {deployment.tokens['manager_a']}"}) as manager:
        assert manager.get(f"/api/v1/badges/{dev}").json()["battery_pct"] == 9


def test_a_badge_drifting_past_the_accuracy_target_is_asked_for_a_fix(deployment: LiveDeployment) -> None:
    """GNSS on demand through the real server: a walk with GNSS only in its first minute, posted
    as TTS webhooks; once its 95 % radius exceeds facility A's target (10 m, the default) the
    badge's push endpoint receives command 0x02 (fix now), and the badge shows when it was asked."""
    from tests.storage.test_fix_on_demand import dead_reckoning_walk

    dev = _eui("c5")
    walk = dead_reckoning_walk()
    shift_s = int(time.time() - 700) - walk.uplinks[0].t0  # the same walk, ending about now
    with tts_push_endpoint() as receiver:
        headers = {"Authorization": f"Bearer {deployment.tokens['ingest_a']}",
                   "X-Downlink-Push": push_url(receiver, dev), "X-Downlink-Apikey": "tts-key"}
        with httpx.Client(base_url=deployment.base_url, headers=headers, timeout=30) as ingest:
            for i, uplink in enumerate(walk.uplinks):
                moved = dataclasses.replace(uplink, t0=uplink.t0 + shift_s)
                body = ttn_uplink_body(dev_eui=dev, f_cnt=i, payload=encode_uplink(moved), application_id="app-a",
                                       received_at=datetime.fromtimestamp(moved.end_s + 1.5, UTC))
                assert ingest.post(TTN, json=body).status_code == 200
        deadline = time.monotonic() + 30
        while not pushed_payloads(receiver, 0x02) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # the others, sent by the dispatcher's workers
        requests = pushed_payloads(receiver, 0x02)
        # One per BADGETRACK_FIX_REQUEST_INTERVAL_S (120 s) of the 10-minute walk at most.
        assert requests and set(requests) == {b"\x02"} and len(requests) <= 6, receiver.requests
    with httpx.Client(base_url=deployment.base_url, timeout=30,
                      headers={"Authorization": f"Bearer {deployment.tokens['manager_a']}"}) as manager:
        badge = manager.get(f"/api/v1/badges/{dev}").json()
    assert badge["fix_requested_at"] is not None and badge["position"]["accuracy_m"] > 10.0
