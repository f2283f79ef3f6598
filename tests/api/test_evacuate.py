"""``POST /facilities/{id}/evacuate`` on the real server (both databases): every active badge
of the facility gets command 0x04 code 3 at a real HTTP receiver standing in for The Things
Stack's push endpoint; the answer names the wearers that could not be told; roles and facilities
are enforced; one audit entry records it."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest

from app.api.app import create_app
from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.api.conftest import make_settings
from tests.api.test_live import TTN, LiveDeployment, _eui, _setup_facilities
from tests.conftest import BACKENDS, backend_database
from tests.http_recorder import Recorder
from tests.live_server import live_server
from tests.mqtt.stand_in import LOOPBACK_PUSH, pushed_downlinks, tts_push_endpoint

EVACUATE = b"\x04\x03"


@pytest.fixture(scope="module", params=BACKENDS)
def deployment(request: pytest.FixtureRequest) -> Iterator[LiveDeployment]:
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-evacuate-") as tmp:
        with backend_database(request.param, Path(tmp)) as database_url:
            upgrade(database_url)
            # Only evacuations pushed, to the TTS stand-in on loopback.
            settings = make_settings(database_url, BADGETRACK_FIX_ON_DEMAND=False, **LOOPBACK_PUSH)
            app = create_app(settings)
            with live_server(app) as base_url:
                facility_a, facility_b, tokens = _setup_facilities(base_url, app)
                yield LiveDeployment(base_url, app, settings, database_url, facility_a, facility_b, tokens)


def _client(deployment: LiveDeployment, token: str) -> httpx.Client:
    return httpx.Client(base_url=deployment.base_url, headers={"Authorization": f"Bearer {deployment.tokens[token]}"},
                        timeout=30)


def _heard(deployment: LiveDeployment, dev: str, *, ingest: str, application: str, push: str | None) -> None:
    """One uplink of ``dev`` through the TTS webhook, with a downlink push route when ``push``."""
    uplink = Uplink(t0=int(time.time() - 40), segments=(Segment(0, 30.0, 0.0, 0.0),))
    headers = {"X-Downlink-Push": push, "X-Downlink-Apikey": "tts-key"} if push else {}
    body = ttn_uplink_body(dev_eui=dev, f_cnt=1, payload=encode_uplink(uplink), application_id=application,
                           received_at=datetime.now(UTC))
    with _client(deployment, ingest) as client:
        assert client.post(TTN, json=body, headers=headers).status_code == 200


def _pushed(receiver: Recorder) -> dict[str, bytes]:
    """DevEUI -> the fPort-2 payload pushed to it."""
    downlinks = pushed_downlinks(receiver)
    assert all(d.batch == 1 and d.f_port == 2 and d.api_key == "tts-key" for d in downlinks), downlinks
    return {d.device: d.payload for d in downlinks}


def test_every_active_wearer_is_told_and_the_unreachable_are_named(deployment: LiveDeployment) -> None:
    with tts_push_endpoint() as receiver:
        def push(application: str, dev: str) -> str:
            return receiver.url(f"/api/v3/as/applications/{application}/webhooks/bt/devices/{dev}/down/push")

        reachable = [_eui("e1"), _eui("e2")]
        silent, off, other = _eui("e3"), _eui("e4"), _eui("e5")
        for dev in reachable + [off]:
            _heard(deployment, dev, ingest="ingest_a", application="app-a", push=push("app-a", dev))
        _heard(deployment, silent, ingest="ingest_a", application="app-a", push=None)  # no downlinks enabled
        _heard(deployment, other, ingest="ingest_b", application="app-b", push=push("app-b", other))
        with _client(deployment, "admin_a") as admin, _client(deployment, "manager_a") as manager, \
                _client(deployment, "operator") as operator:
            assert admin.put(f"/api/v1/badges/{off}", json={"active": False}).status_code == 200  # not worn
            url_a = f"/api/v1/facilities/{deployment.facility_a}/evacuate"
            assert manager.post(url_a).status_code == 403
            assert admin.post(f"/api/v1/facilities/{deployment.facility_b}/evacuate").status_code == 404
            assert admin.post("/api/v1/facilities/999999/evacuate").status_code == 404

            response = admin.post(url_a)
            assert response.status_code == 200, response.text
            result = response.json()
            # Earlier tests of this module's deployment may have added badges of facility A.
            assert {item["badge"] for item in result["unreached"]} >= {silent}
            assert all("X-Downlink-Push" in item["reason"] or "network server" in item["reason"]
                       for item in result["unreached"])
            pushed = _pushed(receiver)
            assert {dev: pushed.get(dev) for dev in reachable} == {dev: EVACUATE for dev in reachable}
            assert off not in pushed and other not in pushed  # inactive; another facility
            assert result["queued"] == len(pushed) and result["unknown"] == []

            named = admin.post(url_a, json={"badges": [off.upper(), "ffffffffffffff01"]}).json()
            assert named["queued"] == 1 and named["unknown"] == ["ffffffffffffff01"]  # named: even if inactive
            assert _pushed(receiver)[off] == EVACUATE
            assert admin.post(url_a, json={"badges": ["not-a-eui"]}).status_code == 422

            assert operator.post(f"/api/v1/facilities/{deployment.facility_b}/evacuate").json()["queued"] == 1
            assert _pushed(receiver)[other] == EVACUATE

            audit = admin.get("/api/v1/audit", params={"action": "downlink"}).json()["items"]
            evacuations = [entry for entry in audit if (entry["detail"] or {}).get("evacuate")]
            assert len(evacuations) == 2 and evacuations[-1]["facility_id"] == deployment.facility_a
            first = evacuations[-1]["detail"]  # listed newest first: the first call, facility-wide
            assert silent in first["unreached"] and first["payload_hex"] == "0403"
