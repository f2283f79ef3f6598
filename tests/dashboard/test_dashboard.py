"""The live map (app/api/static/dashboard, app/api/dashboard.py): its model under node, the files
served without a key, every API call of the page present in the API, and the page itself in a
real headless Chromium against a real server holding a walk through a restricted zone (its DOM
after load, and a user's clicks driven over the DevTools protocol)."""

from __future__ import annotations

import re
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest

from app.api.app import create_app
from app.api.dashboard import DASHBOARD_DIR
from fusion.geodesy import LocalFrame
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.alert_walks import box, straight_walk
from tests.api.conftest import ADMIN_TOKEN, INGEST_TOKEN, ORIGIN_A, create_key, make_settings
from tests.dashboard.browser import chromium_page, headless_command
from tests.live_server import live_server
from tests.tools import require_tool

MODEL_TESTS = Path(__file__).with_name("map.test.mjs")
DEV = "70b3d57ed000da5b"
ZONE = "crane swing"


@dataclass(frozen=True)
class Served:
    base_url: str
    openapi_paths: list[str]


@pytest.fixture(scope="module")
def served() -> Iterator[Served]:
    """A server on SQLite (the page is the same on both databases) with a restricted zone and
    one badge that walked through it in the last minutes."""
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-dashboard-") as tmp:
        database_url = f"sqlite:///{tmp}/dashboard.db"
        upgrade(database_url)
        app = create_app(make_settings(database_url))
        with live_server(app) as base_url:
            frame = LocalFrame(*ORIGIN_A)
            admin = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
            ingest = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {INGEST_TOKEN}"})
            with admin, ingest:
                zone = {"name": ZONE, "kind": "restricted", "geometry": box(frame, (60.0, 120.0), (-30.0, 30.0))}
                assert admin.post("/api/v1/geofences", json=zone).status_code == 201
                walk = straight_walk(frame, start=(0.0, 0.0), legs=[(200.0, 0.0)], seed=3,
                                     start_time_s=int(time.time() - 420), duration_s=300.0)
                for i, uplink in enumerate(walk.uplinks):
                    body = ttn_uplink_body(dev_eui=DEV, f_cnt=i, payload=encode_uplink(uplink),
                                           received_at=datetime.fromtimestamp(uplink.end_s + 1.5, UTC))
                    assert ingest.post("/api/v1/ingest/ttn", json=body).status_code == 200
                alerts = admin.get("/api/v1/alerts", params={"badge": DEV}).json()["items"]
                assert [a["type"] for a in alerts] == ["geofence_exit", "geofence_enter"]
                paths = list(admin.get("/openapi.json").json()["paths"])
            yield Served(base_url, paths)


def test_the_model_and_geometry_pass_their_node_tests() -> None:
    node = require_tool("node", "the dashboard's model and geometry")
    completed = subprocess.run([node, "--test", str(MODEL_TESTS)], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stdout[-4000:] + completed.stderr[-2000:]
    passed = re.search(r"^# pass (\d+)$", completed.stdout, re.MULTILINE)
    assert passed and int(passed.group(1)) >= 5 and "# fail 0" in completed.stdout, completed.stdout[-2000:]


def test_the_page_is_served_without_a_key_and_the_root_leads_to_it(served: Served) -> None:
    with httpx.Client(base_url=served.base_url) as client:
        root = client.get("/")
        assert root.status_code == 307 and root.headers["location"] == "/dashboard/"
        for name, kind in [("", "text/html"), ("dashboard.js", "javascript"), ("map.js", "javascript"),
                           ("dashboard.css", "text/css")]:
            response = client.get(f"/dashboard/{name}")
            assert response.status_code == 200 and kind in response.headers["content-type"], (name, response)
        assert client.get("/dashboard/missing.js").status_code == 404
        assert client.get("/api/v1/badges").status_code == 401  # the data still needs a key


def _template_regex(path: str) -> re.Pattern[str]:
    return re.compile("^" + re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(path)) + "$")


def test_every_api_call_of_the_page_exists(served: Served) -> None:
    """The page's REST paths (``api(...)`` calls) are operations of the OpenAPI document: a
    renamed route fails here, not in a manager's browser (its WebSocket: the browser test)."""
    source = (DASHBOARD_DIR / "dashboard.js").read_text()
    calls = re.findall(r"api\([`\"](/[^`\"]*)[`\"]", source)
    assert len(calls) >= 5, calls
    templates = [_template_regex(path) for path in served.openapi_paths]
    for call in calls:
        path = "/api/v1" + re.sub(r"\$\{[^}]+\}", "X", call).split("?")[0]
        assert any(t.match(path) for t in templates), f"{call} -> {path} is not in the API"


def _dump_dom(url: str) -> str:
    """The page's DOM after its scripts ran (fetches, the WebSocket, rendering): headless Chromium,
    with virtual time so that it does not depend on the machine's speed."""
    chromium = require_tool("chromium", "the dashboard in a browser")
    with tempfile.TemporaryDirectory(prefix="bt-chromium-", ignore_cleanup_errors=True) as profile:
        completed = subprocess.run(
            headless_command(chromium, profile, "--virtual-time-budget=10000", "--dump-dom", url),
            capture_output=True, text=True, timeout=120,
        )
    assert completed.returncode == 0, completed.stderr[-3000:]
    return completed.stdout


def _text(html: str) -> str:
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", html))


def test_the_page_shows_the_fleet_and_its_alerts_in_a_browser(served: Served) -> None:
    html = _dump_dom(f"{served.base_url}/dashboard/#token={ADMIN_TOKEN}&badge={DEV.upper()}")
    status = re.search(r'id="connection" class="([^"]+)"', html)
    assert status and status.group(1) == "status open", status  # the live stream is connected
    badges = re.search(r'<table id="badges">.*?</table>', html, re.DOTALL)
    assert badges is not None
    rows = re.findall(r"<tr[^>]*>.*?</tr>", badges.group(0).split("<tbody>")[1], re.DOTALL)
    # One badge: its display name (the TTS device id the demo body gives) and the DevEUI on hover.
    assert len(rows) == 1 and f"<td>badge-{DEV[-6:]}</td>" in rows[0] and f'title="{DEV}"' in rows[0], rows
    assert 'class="selected' in rows[0], rows  # named in the link (#badge=, any case): selected
    assert re.search(r"\d+\.\d m", rows[0]), rows  # its 95 % radius
    alerts = _text(re.search(r'<ol id="alerts">(.*?)</ol>', html, re.DOTALL).group(1))  # type: ignore[union-attr]
    assert f"left {ZONE}" in alerts and f"entered {ZONE}" in alerts, alerts
    assert alerts.count("acknowledge") == 1, alerts  # the entry is the alarm; the exit is the all-clear
    assert "<dialog" in html and 'id="login" open' not in html
    # The selected badge's track was read (the audit log records every track read): the half
    # hour up to its newest position, smoothed (the checkbox's default).
    with httpx.Client(base_url=served.base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as admin:
        reads = [e for e in admin.get("/api/v1/audit", params={"limit": 100}).json()["items"]
                 if e["action"] == "track" and e["badge"] == DEV]
        newest = datetime.fromisoformat(admin.get(f"/api/v1/badges/{DEV}").json()["position"]["time"])
    assert len(reads) == 1 and reads[0]["detail"]["smooth"] is True, reads
    start, end = (datetime.fromisoformat(reads[0][k]) for k in ("range_start", "range_end"))
    assert abs((end - newest).total_seconds()) <= 1.5 and abs((end - start).total_seconds() - 1800) <= 1


def test_without_a_key_the_page_asks_for_one(served: Served) -> None:
    html = _dump_dom(f"{served.base_url}/dashboard/")
    assert re.search(r'<dialog id="login" open', html), html[:2000]
    assert "<tbody></tbody>" in html


def test_evacuating_from_the_page_names_the_wearers_it_could_not_tell(served: Served) -> None:
    """The facility's Evacuate button (confirmed) calls POST /facilities/{id}/evacuate; the page
    reports the count queued and names the badges without a downlink route (this one posted
    without TTS's push headers); a manager is told the key may not."""
    chromium = require_tool("chromium", "the dashboard in a browser")
    with httpx.Client(base_url=served.base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as admin:
        _, manager_token = create_key(admin, "manager", "dashboard-evacuate-manager")
        report = ("!document.querySelector('#evacuation').hidden && "
                  "!document.querySelector('#evacuation').textContent.startsWith('Sending') && "
                  "document.querySelector('#evacuation').textContent")
        with chromium_page(chromium, f"{served.base_url}/dashboard/#token={ADMIN_TOKEN}") as page:
            page.wait_for("!document.querySelector('#evacuate').hidden")
            page.evaluate("window.confirm = () => false; document.querySelector('#evacuate').click()")
            time.sleep(0.5)
            assert page.evaluate("document.querySelector('#evacuation').hidden") is True  # cancelled: nothing sent
        for token, expected in ((manager_token, "may not evacuate"),
                                (ADMIN_TOKEN, f"queued for 0 badge(s). 1 could not be told, find them another way: "
                                              f"badge-{DEV[-6:]}.")):
            with chromium_page(chromium, f"{served.base_url}/dashboard/#token={token}") as page:
                page.wait_for("!document.querySelector('#evacuate').hidden")
                page.evaluate("window.confirm = () => true; document.querySelector('#evacuate').click()")
                assert expected in page.wait_for(report)
        evacuations = [entry for entry in admin.get("/api/v1/audit", params={"action": "downlink"}).json()["items"]
                       if (entry["detail"] or {}).get("evacuate")]
    assert len(evacuations) == 1 and evacuations[0]["detail"]["unreached"] == [DEV]  # the manager's: refused


def test_an_alarm_is_acknowledged_from_the_page_and_a_manager_is_told_it_may_not(served: Served) -> None:
    """Driven in Chromium over the DevTools protocol: a manager's click is refused with a
    message and changes nothing; an admin's click acknowledges the alarm on the server, and the
    page shows it taken (no button, the item marked). Runs last: it acknowledges."""
    chromium = require_tool("chromium", "the dashboard in a browser")
    with httpx.Client(base_url=served.base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as admin:
        _, manager_token = create_key(admin, "manager", "dashboard-manager")
        ready = ("document.querySelector('#connection').className === 'status open' && "
                 "document.querySelectorAll('#alerts button').length === 1")
        with chromium_page(chromium, f"{served.base_url}/dashboard/#token={manager_token}") as page:
            page.wait_for(ready)
            page.evaluate("document.querySelector('#alerts button').click()")
            message = page.wait_for("!document.querySelector('#ack-error').hidden && "
                                    "document.querySelector('#ack-error').textContent")
            assert "may not acknowledge" in message
            assert page.evaluate("document.querySelectorAll('#alerts button').length") == 1
        alarm = next(a for a in admin.get("/api/v1/alerts", params={"badge": DEV}).json()["items"]
                     if a["details"]["alarm"])
        assert alarm["acknowledged_at"] is None

        with chromium_page(chromium, f"{served.base_url}/dashboard/#token={ADMIN_TOKEN}") as page:
            page.wait_for(ready)
            page.evaluate("document.querySelector('#alerts button').click()")
            page.wait_for("document.querySelectorAll('#alerts button').length === 0 && "
                          "document.querySelectorAll('#alerts li.acked').length === 1")
        taken = next(a for a in admin.get("/api/v1/alerts", params={"badge": DEV}).json()["items"]
                     if a["id"] == alarm["id"])
        assert taken["acknowledged_at"] is not None and taken["acknowledged_by"] is not None
