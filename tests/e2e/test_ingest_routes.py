"""The ingest webhooks and the downlink route over real HTTP: bad input first, then the happy paths."""

from __future__ import annotations

import base64
import json
import secrets
import time
from datetime import UTC, datetime

from app.notify.mqtt import MqttOptions
from fusion.uplink import Segment, Status, Uplink
from ingest.chirpstack import chirpstack_up_body
from ingest.codec import encode_uplink
from ingest.device_identity import derived_dev_eui
from ingest.ttn import ttn_uplink_body
from tests.e2e.conftest import Server, serve
from tests.mqtt.broker import broker_options, broker_url, subscriber, unique
from tests.mqtt.stand_in import pushed_downlinks, tts_push_endpoint

TTN = "/api/v1/ingest/ttn"
CHIRPSTACK = "/api/v1/ingest/chirpstack"


def _eui() -> str:
    return secrets.token_hex(8)


def _payload() -> bytes:
    # t0 near the reception time: the pipeline refuses badge clocks far from it.
    return encode_uplink(Uplink(t0=int(time.time()) - 60, segments=(Segment(12, 6.3, 7.25, 3.5),)))


def _ttn(dev_eui: str, f_cnt: int = 1, payload: bytes | None = None) -> dict:
    return ttn_uplink_body(
        dev_eui=dev_eui, f_cnt=f_cnt, payload=_payload() if payload is None else payload, received_at=datetime.now(UTC)
    )


# ----------------------------------------------------------------------------- auth


def test_ingest_needs_the_ingest_token(server: Server) -> None:
    body = _ttn(_eui())
    with server.client(None) as anonymous:
        assert anonymous.post(TTN, json=body).status_code == 401
        assert anonymous.post(CHIRPSTACK, params={"event": "up"}, json=body).status_code == 401
    with server.client("not-a-key") as wrong:
        response = wrong.post(TTN, json=body)
        assert response.status_code == 401 and response.headers["www-authenticate"].startswith("Bearer")
    for token in (server.admin_token, server.operator_token):
        with server.client(token) as other_role:
            assert other_role.post(TTN, json=body).status_code == 403
            assert other_role.post(CHIRPSTACK, params={"event": "up"}, json=body).status_code == 403


# ----------------------------------------------------------------------------- bad bodies


BAD_BODIES = [
    (b"", "empty body"),
    (b"{not json", "not JSON"),
    (b"\xff\xfe\x00garbage", "not JSON"),
    (b"[1, 2, 3]", "JSON object"),
    (b'"uplink"', "JSON object"),
    (b'{"end_device_ids": {"dev_eui": NaN}}', "not JSON"),
    (b'{"a": "\\u0000"}', "NUL"),
    (b'{"a": {"b": ["\\ud800"]}}', "unpaired surrogate"),
    (b'{"\\udfff": 1}', "unpaired surrogate"),
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
]


def test_a_body_that_is_not_a_json_object_is_400_with_a_reason(server: Server) -> None:
    with server.ingest() as client:
        for content, reason in BAD_BODIES:
            for path, params in ((TTN, {}), (CHIRPSTACK, {"event": "up"})):
                response = client.post(path, params=params, content=content,
                                       headers={"Content-Type": "application/json"})
                assert response.status_code == 400, (content[:20], response.text)
                assert reason in response.json()["detail"], (content[:20], response.text)


def test_a_too_large_body_is_413_declared_or_streamed(server: Server) -> None:
    big = json.dumps({"pad": "x" * (server.settings.max_ingest_body_bytes + 10)}).encode()
    with server.ingest() as client:
        assert client.post(TTN, content=big).status_code == 413

        def chunks():  # no Content-Length: chunked transfer encoding
            for start in range(0, len(big), 65536):
                yield big[start : start + 65536]

        assert client.post(CHIRPSTACK, params={"event": "up"}, content=chunks()).status_code == 413


def test_json_that_is_not_a_network_server_message_is_422_with_a_reason(server: Server) -> None:
    with server.ingest() as client:
        response = client.post(TTN, json={"hello": "world"})
        assert response.status_code == 422 and "end_device_ids" in response.json()["detail"]
        bad_eui = _ttn("zz" * 8)
        response = client.post(TTN, json=bad_eui)
        assert response.status_code == 422 and "dev_eui" in response.json()["detail"]
        response = client.post(CHIRPSTACK, params={"event": "up"}, json={"fCnt": 1})
        assert response.status_code == 422 and "deviceInfo" in response.json()["detail"]


def test_values_the_schema_cannot_hold_are_4xx_never_5xx(server: Server) -> None:
    long_ids = [
        (TTN, {}, ttn_uplink_body(dev_eui=_eui(), f_cnt=1, payload=_payload(), received_at=datetime.now(UTC),
                                  application_id="a" * 5000)),
        (TTN, {}, ttn_uplink_body(dev_eui=_eui(), f_cnt=1, payload=_payload(), received_at=datetime.now(UTC),
                                  device_id="d" * 5000)),
        (CHIRPSTACK, {"event": "up"}, chirpstack_up_body(dev_eui=_eui(), f_cnt=1, payload=_payload(),
                                                         received_at=datetime.now(UTC), device_name="n" * 5000)),
    ]
    # A network server whose clock says the end of the calendar (or its beginning).
    broken_clocks = [datetime(9999, 12, 31, 23, 59, tzinfo=UTC), datetime(1, 1, 1, tzinfo=UTC)]
    with server.ingest() as client:
        for path, params, body in long_ids:
            response = client.post(path, params=params, json=body)
            # SQLite does not enforce VARCHAR lengths (stored: 200); PostgreSQL does (refused: 422).
            assert response.status_code in (200, 422), response.text
            if response.status_code == 422:
                assert "not storable" in response.json()["detail"]
        for received_at in broken_clocks:
            body = ttn_uplink_body(dev_eui=_eui(), f_cnt=1, payload=_payload(), received_at=received_at)
            response = client.post(TTN, json=body)
            assert response.status_code == 422, response.text
            assert "not a plausible network-server time" in response.json()["detail"]


def test_chirpstack_event_parameter_is_required_and_checked(server: Server) -> None:
    body = chirpstack_up_body(dev_eui=_eui(), f_cnt=0, payload=_payload(), received_at=datetime.now(UTC))
    with server.ingest() as client:
        missing = client.post(CHIRPSTACK, json=body)
        assert missing.status_code == 400 and "event" in missing.json()["detail"]
        for bad in ("", "up/../x", "x" * 33):
            assert client.post(CHIRPSTACK, params={"event": bad}, json=body).status_code == 400


# ----------------------------------------------------------------------------- accepted messages


def test_uplinks_events_duplicates_and_decode_errors_are_2xx(server: Server) -> None:
    ttn_eui, cs_eui = _eui(), _eui()
    with server.ingest() as client:
        payload = _payload()  # once: a retry carries the same bytes
        first = client.post(TTN, json=_ttn(ttn_eui, f_cnt=0, payload=payload))
        assert first.status_code == 200, first.text
        assert first.json()["status"] == "processed" and first.json()["dev_eui"] == ttn_eui
        assert isinstance(first.json()["uplink_id"], int)
        again = client.post(TTN, json=_ttn(ttn_eui, f_cnt=0, payload=payload))
        assert again.status_code == 200 and again.json()["status"] == "duplicate"

        broken = client.post(TTN, json=_ttn(ttn_eui, f_cnt=7, payload=bytes.fromhex("2065ad7a0000")))
        assert broken.status_code == 200 and broken.json()["status"] == "decode_error"

        up = chirpstack_up_body(dev_eui=cs_eui, f_cnt=0, payload=_payload(), received_at=datetime.now(UTC))
        response = client.post(CHIRPSTACK, params={"event": "up"}, json=up)
        assert response.status_code == 200 and response.json()["status"] == "processed"
        status_event = {
            "deduplicationId": "x",
            "time": datetime.now(UTC).isoformat(),
            "deviceInfo": up["deviceInfo"],
            "margin": 7,
            "batteryLevel": 55.0,
        }
        for event in ("status", "join", "log", "location"):
            response = client.post(CHIRPSTACK, params={"event": event}, json=status_event)
            assert response.status_code == 200, (event, response.text)
            assert response.json()["status"] in ("event", "ignored")

    with server.admin() as admin:
        listed = admin.get("/api/v1/uplinks", params={"badge": ttn_eui, "status": "decode_error"})
        assert listed.status_code == 200, listed.text
        (item,) = listed.json()["items"]
        assert item["payload_hex"] == "2065ad7a0000" and "version" in item["error"]
        badge = admin.get(f"/api/v1/badges/{cs_eui}")
        assert badge.status_code == 200 and badge.json()["battery_pct"] == 55

    # ChirpStack's protobuf JSON omits zero values: a status event with no battery level is an
    # unknown level, not an empty battery (no low_battery alert, the known level stays).
    unknown_level = {"deduplicationId": "y", "time": datetime.now(UTC).isoformat(), "deviceInfo": up["deviceInfo"]}
    with server.ingest() as client:
        response = client.post(CHIRPSTACK, params={"event": "status"}, json=unknown_level)
        assert response.status_code == 200 and response.json()["status"] == "event", response.text
    with server.admin() as admin:
        assert admin.get(f"/api/v1/badges/{cs_eui}").json()["battery_pct"] == 55
        alerts = admin.get("/api/v1/alerts", params={"badge": cs_eui, "type": "low_battery"}).json()["items"]
        assert alerts == []


def test_uplinks_of_a_device_without_dev_eui_are_stored_and_processed(server: Server) -> None:
    """A TTS ABP device registered without DevEUI: identified by application and device id,
    under the EUI derived from them (ingest/device_identity.py), uplink after uplink."""
    application_id, device_id = unique("abp-app"), unique("abp-badge")
    key = derived_dev_eui("ttn", application_id, device_id)
    t0 = int(time.time()) - 120
    with server.ingest() as client:
        for f_cnt, start in ((1, t0), (2, t0 + 30)):
            body = ttn_uplink_body(dev_eui=_eui(), f_cnt=f_cnt, received_at=datetime.now(UTC),
                                   payload=encode_uplink(Uplink(t0=start, segments=(Segment(12, 6.3, 7.25, 3.5),))),
                                   application_id=application_id, device_id=device_id)
            del body["end_device_ids"]["dev_eui"], body["end_device_ids"]["join_eui"]
            response = client.post(TTN, json=body)
            assert response.status_code == 200, response.text
            assert response.json()["status"] == "processed" and response.json()["dev_eui"] == key
    with server.admin() as admin:
        badge = admin.get(f"/api/v1/badges/{key}")
        assert badge.status_code == 200, badge.text
        assert badge.json()["application_id"] == application_id and badge.json()["display_name"] == device_id
        assert badge.json()["last_uplink_at"] is not None
        archived = admin.get("/api/v1/uplinks", params={"badge": key}).json()["items"]
        assert sorted(item["f_cnt"] for item in archived) == [1, 2]
        assert {item["status"] for item in archived} == {"processed"}


def _status_uplink(t0: int, battery_pct: int, *, panic: bool = False) -> bytes:
    return encode_uplink(Uplink(t0=t0, segments=(Segment(12, 6.3, 7.25, 3.5),),
                                status=Status(battery_pct, 3, 24), panic=panic))


def test_simulated_uplinks_are_archived_apart_and_never_move_the_live_state(server: Server) -> None:
    """The console's "Simulate uplink" on a real wearer's device: a flat battery and a panic that
    never happened must not reach the badge, its track or its alerts."""
    dev_eui, t0 = _eui(), int(time.time()) - 300
    real = ttn_uplink_body(dev_eui=dev_eui, f_cnt=1, payload=_status_uplink(t0, 80), received_at=datetime.now(UTC))
    simulated = ttn_uplink_body(dev_eui=dev_eui, f_cnt=1, payload=_status_uplink(t0 + 60, 5, panic=True),
                                received_at=datetime.now(UTC))
    simulated["simulated"] = True
    with server.ingest() as client:
        assert client.post(TTN, json=real).json()["status"] == "processed"
        with server.admin() as admin:
            before = admin.get(f"/api/v1/badges/{dev_eui}").json()
        response = client.post(TTN, json=simulated)
        assert response.status_code == 200, response.text
        assert response.json()["status"] == "simulated" and isinstance(response.json()["uplink_id"], int)
        assert client.post(TTN, json=simulated).json()["status"] == "duplicate"  # a retry stays one row
    with server.admin() as admin:
        after = admin.get(f"/api/v1/badges/{dev_eui}").json()
        assert after == before
        assert admin.get("/api/v1/alerts", params={"badge": dev_eui}).json()["items"] == []
        (archived,) = admin.get("/api/v1/uplinks", params={"badge": dev_eui, "status": "simulated"}).json()["items"]
        assert archived["id"] == response.json()["uplink_id"] and archived["simulated"] is True
        (live,) = admin.get("/api/v1/uplinks", params={"badge": dev_eui, "status": "processed"}).json()["items"]
        assert live["simulated"] is False


def test_a_facility_can_opt_in_to_processing_simulated_uplinks(server: Server) -> None:
    application_id, dev_eui = unique("sim-app"), _eui()
    with server.client(server.operator_token) as operator:
        site = operator.post("/api/v1/facilities", json={"name": unique("sim-site"), "applications": [application_id]})
        assert site.status_code == 201 and site.json()["process_simulated_uplinks"] is False, site.text
        changed = operator.put(f"/api/v1/facilities/{site.json()['id']}", json={"process_simulated_uplinks": True})
        assert changed.status_code == 200 and changed.json()["process_simulated_uplinks"] is True, changed.text
    body = ttn_uplink_body(dev_eui=dev_eui, f_cnt=1, payload=_status_uplink(int(time.time()) - 60, 55),
                           received_at=datetime.now(UTC), application_id=application_id)
    body["simulated"] = True
    with server.ingest() as client:
        assert client.post(TTN, json=body).json()["status"] == "processed"
    with server.client(server.operator_token) as operator:
        assert operator.get(f"/api/v1/badges/{dev_eui}").json()["battery_pct"] == 55
        (item,) = operator.get("/api/v1/uplinks", params={"badge": dev_eui}).json()["items"]
        assert item["status"] == "processed" and item["simulated"] is True


# ----------------------------------------------------------------------------- downlinks


def test_downlink_to_a_ttn_badge_uses_the_push_url_of_its_webhook(server: Server) -> None:
    dev_eui = _eui()
    with tts_push_endpoint() as tts:
        push_url = f"{tts.base_url}/api/v3/as/applications/demo/webhooks/bt/devices/b1/down/push"
        headers = {"X-Downlink-Push": push_url, "X-Downlink-Apikey": "NNSXS.E2EKEY"}
        with server.ingest() as client:
            assert client.post(TTN, json=_ttn(dev_eui), headers=headers).status_code == 200
        with server.admin() as admin:
            response = admin.post(
                f"/api/v1/badges/{dev_eui.upper()}/downlink",
                json={"commands": [{"cmd": "fix_now"}, {"cmd": "alert", "code": 1}]},
            )
        # The admin's downlink, and the GNSS request the badge's first uplink triggered by itself
        # (no position yet: app/pipeline/gnss_on_demand.py; sent after that uplink's commit, not audited).
        deadline = time.monotonic() + 10
        while len(tts.requests) < 2 and time.monotonic() < deadline:  # the GNSS request is asynchronous
            time.sleep(0.05)
    assert response.status_code == 202, response.text
    assert response.json() == {
        "status": "queued", "dev_eui": dev_eui, "network": "ttn", "f_port": 2, "payload_hex": "020401"
    }
    downlinks = pushed_downlinks(tts)
    assert all(d.batch == 1 and d.f_port == 2 and d.api_key == "NNSXS.E2EKEY" for d in downlinks), downlinks
    assert sorted(d.payload.hex() for d in downlinks) == ["02", "020401"], downlinks
    with server.admin() as admin:
        audit = admin.get("/api/v1/audit", params={"badge": dev_eui}).json()["items"]
    assert [(entry["action"], entry["detail"]["payload_hex"]) for entry in audit] == [("downlink", "020401")]


def test_downlink_to_a_chirpstack_badge_lands_on_the_broker(database_url: str) -> None:
    options = broker_options()
    with serve(database_url, BADGETRACK_MQTT_URL=broker_url()) as server:
        _downlink_to_a_chirpstack_badge(server, options)


def _downlink_to_a_chirpstack_badge(server: Server, options: MqttOptions) -> None:
    dev_eui, application_id = _eui(), unique("app")
    up = chirpstack_up_body(
        dev_eui=dev_eui, f_cnt=0, payload=_payload(), received_at=datetime.now(UTC), application_id=application_id
    )
    topic = f"application/{application_id}/device/{dev_eui}/command/down"
    with subscriber(options, topic) as received, server.admin() as admin:
        with server.ingest() as client:
            assert client.post(CHIRPSTACK, params={"event": "up"}, json=up).status_code == 200
        commands = [{"cmd": "uplink_interval", "seconds": 60}, {"cmd": "gnss_interval", "seconds": 900}]
        response = admin.post(f"/api/v1/badges/{dev_eui}/downlink", json={"commands": commands})
        assert response.status_code == 202, response.text
        # The admin's, and (either side of it) the GNSS request of the badge's first uplink.
        bodies = [json.loads(received.get(timeout=10).payload) for _ in range(2)]
    assert all(body["devEui"] == dev_eui for body in bodies)
    assert sorted(base64.b64decode(body["data"]).hex() for body in bodies) == ["02", "03003c010384"]


def test_downlink_bad_requests(server: Server) -> None:
    dev_eui = _eui()
    up = chirpstack_up_body(dev_eui=dev_eui, f_cnt=0, payload=_payload(), received_at=datetime.now(UTC))
    with server.ingest() as client:
        assert client.post(CHIRPSTACK, params={"event": "up"}, json=up).status_code == 200
        fix_now = {"commands": [{"cmd": "fix_now"}]}
        assert client.post(f"/api/v1/badges/{dev_eui}/downlink", json=fix_now).status_code == 403
    path = f"/api/v1/badges/{dev_eui}/downlink"
    with server.client(None) as anonymous:
        assert anonymous.post(path, json={"commands": [{"cmd": "fix_now"}]}).status_code == 401
    with server.admin() as admin:
        for bad in (
            {},
            {"commands": []},
            {"commands": [{"cmd": "reboot"}]},
            {"commands": [{"cmd": "alert", "code": 9}]},
            {"commands": [{"cmd": "gnss_interval", "seconds": 70000}]},
            {"commands": [{"cmd": "gnss_interval"}]},
        ):
            assert admin.post(path, json=bad).status_code == 422, bad
        fix_now = {"commands": [{"cmd": "fix_now"}]}
        assert admin.post(f"/api/v1/badges/{_eui()}/downlink", json=fix_now).status_code == 404
        assert admin.post("/api/v1/badges/nothex/downlink", json=fix_now).status_code in (404, 422)
        unreachable = admin.post(path, json={"commands": [{"cmd": "fix_now"}]})
        assert unreachable.status_code == 409 and "MQTT" in unreachable.json()["detail"]


def test_downlink_push_failure_is_502(server: Server) -> None:
    dev_eui = _eui()
    with tts_push_endpoint() as tts:
        tts.answer_status = 403
        headers = {"X-Downlink-Push": f"{tts.base_url}/api/v3/as/applications/a/webhooks/bt/devices/d/down/push",
                   "X-Downlink-Apikey": "revoked"}
        with server.ingest() as client:
            assert client.post(TTN, json=_ttn(dev_eui), headers=headers).status_code == 200
        with server.admin() as admin:
            response = admin.post(f"/api/v1/badges/{dev_eui}/downlink", json={"commands": [{"cmd": "fix_now"}]})
    assert response.status_code == 502 and "403" in response.json()["detail"]



# ----------------------------------------------------------------------------- facilities


def test_a_facility_ingest_key_and_an_application_mapping_place_badges_in_their_facility(server: Server) -> None:
    with server.client(server.operator_token) as operator:
        site_b = operator.post("/api/v1/facilities",
                               json={"name": unique("site-b"), "origin": {"lat": -23.56, "lon": -46.65}})
        assert site_b.status_code == 201, site_b.text
        site_c = operator.post("/api/v1/facilities", json={"name": unique("site-c"), "applications": ["app-of-c"]})
        assert site_c.status_code == 201, site_c.text
        key_b = operator.post("/api/v1/keys",
                              json={"name": "ns-b", "role": "ingest", "facility_id": site_b.json()["id"]})
        assert key_b.status_code == 201, key_b.text
    by_key, by_application = _eui(), _eui()
    with server.client(key_b.json()["token"]) as ingest_b:
        assert ingest_b.post(TTN, json=_ttn(by_key)).json()["status"] == "processed"
    with server.ingest() as bootstrap_ingest:
        body = ttn_uplink_body(dev_eui=by_application, f_cnt=1, payload=_payload(), received_at=datetime.now(UTC),
                               application_id="app-of-c")
        assert bootstrap_ingest.post(TTN, json=body).json()["status"] == "processed"
    with server.client(server.operator_token) as operator:
        assert operator.get(f"/api/v1/badges/{by_key}").json()["facility_id"] == site_b.json()["id"]
        assert operator.get(f"/api/v1/badges/{by_application}").json()["facility_id"] == site_c.json()["id"]
    with server.client(key_b.json()["token"]) as ingest_b:  # site B's key cannot write site C's devices
        refused = ingest_b.post(TTN, json=ttn_uplink_body(
            dev_eui=by_application, f_cnt=2, payload=_payload(), received_at=datetime.now(UTC),
            application_id="app-of-c"))
        assert refused.status_code == 403, refused.text
        assert "does not own the device" in refused.json()["detail"]
    with server.admin() as admin_of_default:  # another facility's badges do not exist for it
        assert admin_of_default.get(f"/api/v1/badges/{by_key}").status_code == 404
        assert admin_of_default.post(
            f"/api/v1/badges/{by_key}/downlink", json={"commands": [{"cmd": "fix_now"}]}
        ).status_code == 404
