"""GNSS on demand by interval end to end: with ``BADGETRACK_GNSS_POLICY=interval`` a walk that
dead-reckons past facility A's accuracy target, posted as TTS webhooks to the real server, makes
the badge's push endpoint (a loopback receiver standing in for TTS) receive command 0x01 with
the policy's interval, within the facility's daily downlink budget, and never a 0x02."""

from __future__ import annotations

import dataclasses
import struct
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest

from app.api.app import create_app
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.api.conftest import ADMIN_TOKEN, INGEST_TOKEN, make_settings
from tests.api.test_alerts_live import push_url, pushed_payloads
from tests.api.test_live import TTN
from tests.conftest import BACKENDS, backend_database
from tests.live_server import live_server
from tests.mqtt.stand_in import LOOPBACK_PUSH, tts_push_endpoint
from tests.storage.test_fix_on_demand import dead_reckoning_walk


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_drifting_badge_gets_its_gnss_interval_set(backend: str) -> None:
    from app.db.migrate import upgrade

    dev = "c0ffee00000001e1"
    walk = dead_reckoning_walk()
    shift_s = int(time.time() - 700) - walk.uplinks[0].t0  # the same walk, ending about now
    with tempfile.TemporaryDirectory(prefix="bt-interval-") as tmp, backend_database(backend, Path(tmp)) as url:
        upgrade(url)
        app = create_app(make_settings(url, BADGETRACK_GNSS_POLICY="interval", **LOOPBACK_PUSH))
        with live_server(app) as base_url, tts_push_endpoint() as receiver:
            with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as admin:
                facility_id = app.state.default_facility_id
                assert admin.get(f"/api/v1/facilities/{facility_id}").json()["daily_downlink_budget"] == 10
            headers = {"Authorization": f"Bearer {INGEST_TOKEN}", "X-Downlink-Push": push_url(receiver, dev),
                       "X-Downlink-Apikey": "tts-key"}
            with httpx.Client(base_url=base_url, headers=headers, timeout=30) as ingest:
                for i, uplink in enumerate(walk.uplinks):
                    moved = dataclasses.replace(uplink, t0=uplink.t0 + shift_s)
                    body = ttn_uplink_body(dev_eui=dev, f_cnt=i, payload=encode_uplink(moved),
                                           application_id="app-a",
                                           received_at=datetime.fromtimestamp(moved.end_s + 1.5, UTC))
                    response = ingest.post(TTN, json=body)
                    assert response.status_code == 200 and response.json()["status"] == "processed", response.text
            deadline = time.monotonic() + 10
            while not pushed_payloads(receiver, 0x01) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)  # any others, sent by the dispatcher's workers
            intervals = [struct.unpack(">BH", p)[1] for p in pushed_payloads(receiver, 0x01)]
            assert 1 <= len(intervals) <= 10 and all(60 <= s <= 1800 for s in intervals), receiver.requests
            assert pushed_payloads(receiver, 0x02) == []
