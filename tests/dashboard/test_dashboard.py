"""The control room (app/api/static/dashboard, app/api/dashboard.py): its model under node, the files
served without a key, every API call of the page present in the API, and the page itself in
Debian's Chromium driven by Playwright with real clicks against a real server holding a walk
through a restricted zone. Every page must log no console error (tests/dashboard/browser.py)."""

from __future__ import annotations

import re
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Locator, Page, expect

from app.api.app import create_app
from app.api.dashboard import DASHBOARD_DIR
from fusion.geodesy import LocalFrame
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.alert_walks import box, straight_walk
from tests.api.conftest import ADMIN_TOKEN, INGEST_TOKEN, ORIGIN_A, create_key, make_settings
from tests.dashboard.browser import PHONE, chromium, open_page
from tests.live_server import live_server
from tests.tools import require_tool

MODEL_TESTS = Path(__file__).with_name("map.test.mjs")
DEV = "70b3d57ed000da5b"
ZONE = "crane swing"
ZONE_NORTH_M, ZONE_EAST_M = (60.0, 120.0), (-30.0, 30.0)  # the restricted zone, local metres
WALK_START_AGO_S = 420


@dataclass(frozen=True)
class Served:
    base_url: str
    openapi_paths: list[str]
    manager_token: str
    walk_start: datetime

    def admin(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})

    def page_url(self, token: str = ADMIN_TOKEN, fragment: str = "") -> str:
        return f"{self.base_url}/dashboard/#token={token}{fragment}"


@pytest.fixture(scope="module")
def served() -> Iterator[Served]:
    """A server on SQLite (the page is the same on both databases) with a restricted zone and
    one badge that walked north through it in the last minutes."""
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-dashboard-") as tmp:
        database_url = f"sqlite:///{tmp}/dashboard.db"
        upgrade(database_url)
        app = create_app(make_settings(database_url))
        with live_server(app) as base_url:
            frame = LocalFrame(*ORIGIN_A)
            admin = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
            ingest = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {INGEST_TOKEN}"},
                                   timeout=30.0)  # the first uplink may compile the numba kernels (cold cache)
            with admin, ingest:
                zone = {"name": ZONE, "kind": "restricted", "geometry": box(frame, ZONE_NORTH_M, ZONE_EAST_M)}
                assert admin.post("/api/v1/geofences", json=zone).status_code == 201
                start_s = int(time.time() - WALK_START_AGO_S)
                walk = straight_walk(frame, start=(0.0, 0.0), legs=[(200.0, 0.0)], seed=3,
                                     start_time_s=start_s, duration_s=300.0)
                for i, uplink in enumerate(walk.uplinks):
                    body = ttn_uplink_body(dev_eui=DEV, f_cnt=i, payload=encode_uplink(uplink),
                                           received_at=datetime.fromtimestamp(uplink.end_s + 1.5, UTC))
                    assert ingest.post("/api/v1/ingest/ttn", json=body).status_code == 200
                alerts = admin.get("/api/v1/alerts", params={"badge": DEV}).json()["items"]
                assert [a["type"] for a in alerts] == ["geofence_exit", "geofence_enter"]
                paths = list(admin.get("/openapi.json").json()["paths"])
                _, manager_token = create_key(admin, "manager", "dashboard-manager")
            yield Served(base_url, paths, manager_token, datetime.fromtimestamp(start_s, UTC))


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium() as launched:
        yield launched


def _ready(page: Page) -> None:
    """Loaded and live: the stream connected and the badge drawn on the map."""
    expect(page.locator("#connection")).to_have_class("status open")
    expect(page.locator(f'.badge-icon[data-badge="{DEV}"]')).to_be_visible()


def test_the_model_passes_its_node_tests() -> None:
    node = require_tool("node", "the dashboard's model")
    completed = subprocess.run([node, "--test", str(MODEL_TESTS)], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stdout[-4000:] + completed.stderr[-2000:]
    passed = re.search(r"^# pass (\d+)$", completed.stdout, re.MULTILINE)
    assert passed and int(passed.group(1)) >= 8 and "# fail 0" in completed.stdout, completed.stdout[-2000:]


def test_the_page_and_its_vendored_libraries_are_served_without_a_key(served: Served) -> None:
    with httpx.Client(base_url=served.base_url) as client:
        root = client.get("/")
        assert root.status_code == 307 and root.headers["location"] == "/dashboard/"
        for name, kind in [("", "text/html"), ("dashboard.js", "javascript"), ("map.js", "javascript"),
                           ("dashboard.css", "text/css"), ("vendor/leaflet-1.9.4/leaflet.js", "javascript"),
                           ("vendor/leaflet-1.9.4/leaflet.css", "text/css"),
                           ("vendor/leaflet-1.9.4/images/layers.png", "image/png"),
                           ("vendor/leaflet-geoman-2.20.2/leaflet-geoman.min.js", "javascript"),
                           ("vendor/leaflet-geoman-2.20.2/leaflet-geoman.css", "text/css")]:
            response = client.get(f"/dashboard/{name}")
            assert response.status_code == 200 and kind in response.headers["content-type"], (name, response)
        for licence in ("leaflet-1.9.4", "leaflet-geoman-2.20.2"):
            assert (DASHBOARD_DIR / "vendor" / licence / "LICENSE").read_text().strip(), licence
        assert client.get("/dashboard/missing.js").status_code == 404
        assert client.get("/api/v1/badges").status_code == 401  # the data still needs a key


def _template_regex(path: str) -> re.Pattern[str]:
    return re.compile("^" + re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(path)) + "$")


def test_every_api_call_of_the_page_exists(served: Served) -> None:
    """The page's REST paths (``api(...)`` and ``apiBlob(...)`` calls) are operations of the
    OpenAPI document: a renamed route fails here, not in a manager's browser."""
    source = (DASHBOARD_DIR / "dashboard.js").read_text()
    calls = re.findall(r"api(?:Blob)?\([`\"](/[^`\"]*)[`\"]", source)
    assert len(calls) >= 12, calls
    templates = [_template_regex(path) for path in served.openapi_paths]
    for call in calls:
        path = "/api/v1" + re.sub(r"\$\{[^}]+\}", "X", call).split("?")[0]
        assert any(t.match(path) for t in templates), f"{call} -> {path} is not in the API"


def test_the_page_shows_the_fleet_and_its_alerts(served: Served, browser: Browser) -> None:
    with open_page(browser, served.page_url(fragment=f"&badge={DEV.upper()}")) as page:
        _ready(page)
        rows = page.locator("#badges tbody tr")
        expect(rows).to_have_count(1)
        row = rows.first
        expect(row).to_have_attribute("title", DEV)
        expect(row.locator("td").first).to_have_text(f"badge-{DEV[-6:]}")  # the TTS device id
        expect(row).to_have_class(re.compile("selected"))  # named in the link (#badge=, any case)
        expect(row.locator("td").nth(3)).to_have_text(re.compile(r"^\d+\.\d m$"))  # its 95 % radius
        alerts = page.locator("#alerts")
        expect(alerts).to_contain_text(f"left {ZONE}")
        expect(alerts).to_contain_text(f"entered {ZONE}")
        expect(page.locator("#alerts button.ack")).to_have_count(1)  # the entry is the alarm; the exit the all-clear
        expect(page.locator(".zone-label")).to_have_text(f"{ZONE} · restricted")  # the kind in words
        expect(page.locator("#login")).not_to_have_attribute("open", "")
        marker = page.locator(f'.badge-icon[data-badge="{DEV}"]')
        expect(marker).to_have_class(re.compile("selected"))
    # The selected badge's track was read (audited): the half hour up to its newest position, smoothed.
    with served.admin() as admin:
        reads = [e for e in admin.get("/api/v1/audit", params={"limit": 100}).json()["items"]
                 if e["action"] == "track" and e["badge"] == DEV]
        newest = datetime.fromisoformat(admin.get(f"/api/v1/badges/{DEV}").json()["position"]["time"])
    assert len(reads) >= 1 and reads[0]["detail"]["smooth"] is True, reads
    start, end = (datetime.fromisoformat(reads[0][k]) for k in ("range_start", "range_end"))
    assert abs((end - newest).total_seconds()) <= 1.5 and abs((end - start).total_seconds() - 1800) <= 1


def test_without_a_key_the_page_asks_for_one_and_opens_with_it(served: Served, browser: Browser) -> None:
    with open_page(browser, f"{served.base_url}/dashboard/", expected_statuses={401}) as page:
        dialog = page.locator("#login")
        expect(dialog).to_have_attribute("open", "")
        expect(page.locator("#badges tbody tr")).to_have_count(0)
        page.locator("#token").fill("not-a-key")
        page.locator("#login button[type=submit]").click()
        expect(page.locator("#login-error")).to_contain_text("Refused")
        page.locator("#token").fill(served.manager_token)
        page.keyboard.press("Enter")
        _ready(page)


def test_a_badge_is_reached_with_the_keyboard(served: Served, browser: Browser) -> None:
    """Tab through the page to the badge's button in the list and press Enter: it is selected
    (the row and the marker); the map's marker takes the focus too, and Enter there selects it."""
    with open_page(browser, served.page_url()) as page:
        _ready(page)
        button = page.locator("#badges tbody button")
        for _ in range(60):
            page.keyboard.press("Tab")
            if button.evaluate("element => element === document.activeElement"):
                break
        else:
            pytest.fail("the badge's button is not reachable with Tab")
        page.keyboard.press("Enter")
        expect(page.locator("#badges tbody tr")).to_have_class(re.compile("selected"))
        marker = page.locator(f'.badge-icon[data-badge="{DEV}"]')
        _drag_map_away(page)  # the badge out of sight: an alert's badge brings it back
        assert not _on_the_map(page, marker)
        page.locator("#alerts button.type").first.click()
        _wait_on_the_map(page, marker)
        expect(marker).to_have_class(re.compile("selected"))
        expect(marker).to_have_attribute("tabindex", "0")


def test_evacuating_from_the_page_names_the_wearers_it_could_not_tell(served: Served, browser: Browser) -> None:
    """Evacuate, dismissed, sends nothing; a manager is told the key may not; an admin's names
    the badge without a downlink route (this one posted without TTS's push headers)."""
    report = "#evacuation"
    with open_page(browser, served.page_url(), accept_dialogs=False) as page:
        _ready(page)
        page.locator("#evacuate").click()
        page.wait_for_timeout(300)
        expect(page.locator(report)).to_be_hidden()
    with open_page(browser, served.page_url(served.manager_token), expected_statuses={403}) as page:
        _ready(page)
        page.locator("#evacuate").click()
        expect(page.locator(report)).to_contain_text("may not evacuate")
    with open_page(browser, served.page_url()) as page:
        _ready(page)
        page.locator("#evacuate").click()
        expect(page.locator(report)).to_contain_text(
            f"queued for 0 badge(s). 1 could not be told, find them another way: badge-{DEV[-6:]}.")
        expect(page.locator("#muster")).to_be_visible()
        page.locator("#muster-end").click()
        expect(page.locator("#muster-elapsed")).to_contain_text("ended")
    with served.admin() as admin:
        evacuations = [entry for entry in admin.get("/api/v1/audit", params={"action": "downlink"}).json()["items"]
                       if (entry["detail"] or {}).get("evacuate")]
    assert len(evacuations) == 1 and evacuations[0]["detail"]["unreached"] == [DEV]  # the manager's: refused


def _map_point(page: Page, lat: float, lon: float) -> tuple[float, float]:
    """The page coordinates of a WGS84 point on the map, from where the page drew the restricted
    zone (its SVG outline, whose corners are known): Web Mercator is linear to far below a pixel
    over a few hundred metres."""
    zone = page.locator('path[stroke="#d62828"]').first.bounding_box()
    assert zone is not None
    frame = LocalFrame(*ORIGIN_A)
    south, west = frame.to_geodetic(ZONE_NORTH_M[0], ZONE_EAST_M[0])
    north, east = frame.to_geodetic(ZONE_NORTH_M[1], ZONE_EAST_M[1])
    return (zone["x"] + (lon - west) / (east - west) * zone["width"],
            zone["y"] + (north - lat) / (north - south) * zone["height"])


def _drag_map_away(page: Page) -> None:
    box_ = page.locator("#map").bounding_box()
    assert box_ is not None
    for _ in range(3):
        page.mouse.move(box_["x"] + box_["width"] * 0.8, box_["y"] + box_["height"] * 0.5)
        page.mouse.down()
        page.mouse.move(box_["x"] + box_["width"] * 0.1, box_["y"] + box_["height"] * 0.5, steps=5)
        page.mouse.up()


def _wait_on_the_map(page: Page, element: Locator, timeout_s: float = 10.0) -> None:
    """Until ``element`` is inside the map (the map's moves are animated)."""
    deadline = time.monotonic() + timeout_s
    while not _on_the_map(page, element):
        assert time.monotonic() < deadline, "not brought onto the map"
        time.sleep(0.1)


def _on_the_map(page: Page, element: Locator) -> bool:
    box_, map_box = element.bounding_box(), page.locator("#map").bounding_box()
    assert box_ is not None and map_box is not None
    return (map_box["x"] <= box_["x"] <= map_box["x"] + map_box["width"]
            and map_box["y"] <= box_["y"] <= map_box["y"] + map_box["height"])


def _draw_polygon(page: Page, corners: list[tuple[float, float]]) -> None:
    """Geoman's polygon tool, one click per corner, closed by a click on the first."""
    page.locator(".leaflet-pm-icon-polygon").click()
    for lat, lon in [*corners, corners[0]]:
        page.mouse.click(*_map_point(page, lat, lon))


def test_an_admin_draws_a_muster_zone_and_the_server_refusal_is_shown_in_place(
        served: Served, browser: Browser) -> None:
    frame = LocalFrame(*ORIGIN_A)
    local_corners = ((130.0, 40.0), (130.0, 80.0), (170.0, 80.0), (170.0, 40.0))
    corners: list[tuple[float, float]] = [frame.to_geodetic(n, e) for n, e in local_corners]
    with open_page(browser, served.page_url(), expected_statuses={422}) as page:
        _ready(page)
        # A bow tie (two crossing edges, lobes of opposite sign): the geofence API refuses it with its reason.
        _draw_polygon(page, [corners[0], corners[2], corners[1], corners[3]])
        page.locator("#zone-name").fill("bad muster")
        page.locator("#zone-save").click()
        expect(page.locator("#zone-error")).to_contain_text(re.compile("Refused: geometry: .*invalid polygon"))
        expect(page.locator("#zone-form")).to_be_visible()  # kept, to cancel or redraw
        page.keyboard.press("Escape")  # from the form: cancelled
        expect(page.locator("#zone-form")).to_be_hidden()
        expect(page.locator("#zone-error")).to_be_hidden()
        _draw_rectangle(page, corners[0], corners[2])  # drawn, then thought better of
        expect(page.locator("#zone-name")).to_be_focused()
        page.locator("#zone-cancel").click()
        expect(page.locator("#zone-form")).to_be_hidden()

        _draw_polygon(page, corners)
        page.locator("#zone-name").fill("gate muster")
        page.locator("#zone-kind").select_option("muster")
        page.locator("#zone-save").click()
        expect(page.locator(".zone-label", has_text="gate muster · muster point")).to_be_visible()
    with served.admin() as admin:
        fences = {f["name"]: f for f in admin.get("/api/v1/geofences").json()}
    assert "bad muster" not in fences and fences["gate muster"]["kind"] == "muster"
    ring = fences["gate muster"]["geometry"]["coordinates"][0]
    assert len(ring) == 5 and ring[0] == ring[-1]
    for (lat, lon), (stored_lon, stored_lat) in zip(corners, ring, strict=False):
        north, east = frame.ned_of_fix(stored_lat, stored_lon)
        expected_north, expected_east = frame.ned_of_fix(lat, lon)
        assert abs(north - expected_north) < 1.0 and abs(east - expected_east) < 1.0  # a pixel is < 1 m here

    # Removal: Geoman's eraser, one click on the zone; then gone from the API.
    with open_page(browser, served.page_url()) as page:
        _ready(page)
        page.locator(".leaflet-pm-icon-delete").click()
        centre = frame.to_geodetic(150.0, 60.0)
        page.mouse.click(*_map_point(page, centre[0], centre[1]))
        expect(page.locator(".zone-label", has_text="gate muster")).to_have_count(0)
    with served.admin() as admin:
        assert "gate muster" not in {f["name"] for f in admin.get("/api/v1/geofences").json()}


def _draw_rectangle(page: Page, corner: tuple[float, float], opposite: tuple[float, float]) -> None:
    """Geoman's rectangle tool: a click on one corner, one on the opposite."""
    page.locator(".leaflet-pm-icon-rectangle").click()
    page.mouse.click(*_map_point(page, *corner))
    page.mouse.click(*_map_point(page, *opposite))


def _drag(page: Page, start: tuple[float, float], end: tuple[float, float]) -> None:
    page.mouse.move(*_map_point(page, *start))
    page.mouse.down()
    x, y = _map_point(page, *end)
    page.mouse.move(x, y, steps=8)
    page.mouse.up()


def test_an_admin_reshapes_a_zone_and_a_refused_shape_is_put_back(served: Served, browser: Browser) -> None:
    """Geoman's edit mode: a corner of the restricted zone dragged across the opposite edge is
    refused by the server (shown in place, the stored shape drawn again); dragged outwards, the
    zone grows on the server."""
    frame = LocalFrame(*ORIGIN_A)
    north_east = frame.to_geodetic(120.0, 30.0)
    with served.admin() as admin:
        fence = next(f for f in admin.get("/api/v1/geofences").json() if f["name"] == ZONE)
    with open_page(browser, served.page_url(), expected_statuses={422}) as page:
        _ready(page)
        page.locator(".leaflet-pm-icon-edit").click()
        _drag(page, north_east, frame.to_geodetic(90.0, -60.0))
        expect(page.locator("#zone-error")).to_contain_text("Refused: geometry")
        with served.admin() as admin:
            assert admin.get(f"/api/v1/geofences/{fence['id']}").json()["geometry"] == fence["geometry"]
        _drag(page, north_east, frame.to_geodetic(140.0, 50.0))  # the stored corner is back where it was
        expect(page.locator("#zone-error")).to_be_hidden()
    with served.admin() as admin:
        reshaped = admin.get(f"/api/v1/geofences/{fence['id']}").json()
    corners = [frame.ned_of_fix(lat, lon) for lon, lat in reshaped["geometry"]["coordinates"][0]]
    assert any(abs(n - 140.0) < 1.0 and abs(e - 50.0) < 1.0 for n, e in corners), corners
    assert reshaped["kind"] == "restricted" and reshaped["name"] == ZONE


def test_fit_and_the_smoothed_track_checkbox(served: Served, browser: Browser) -> None:
    with open_page(browser, served.page_url(fragment=f"&badge={DEV}")) as page:
        _ready(page)
        badge = page.locator(f'.badge-icon[data-badge="{DEV}"]')
        _drag_map_away(page)
        assert not _on_the_map(page, badge)
        page.locator("#fit").click()
        _wait_on_the_map(page, badge)
        _wait_on_the_map(page, page.locator(".zone-label", has_text=ZONE))
        page.locator("#smooth").uncheck()  # the selected badge's track read again, as filtered in real time
        with served.admin() as admin:
            def latest_read() -> dict[str, object]:
                items = admin.get("/api/v1/audit", params={"action": "track", "limit": 1}).json()["items"]
                return dict(items[0]["detail"])
            deadline = time.monotonic() + 10
            while latest_read()["smooth"] is not False and time.monotonic() < deadline:
                time.sleep(0.1)
            assert latest_read()["smooth"] is False


def test_a_tile_server_is_drawn_with_its_attribution(served: Served, browser: Browser) -> None:
    """The facility's tile URL template (here a PNG of the server itself, for every tile) is
    drawn under the zones with its attribution."""
    with served.admin() as admin:
        facility = admin.get("/api/v1/facilities").json()[0]["id"]
        png = f"{served.base_url}/dashboard/vendor/leaflet-1.9.4/images/layers.png"
        tiles = {"tile_url": png + "?z={z}&x={x}&y={y}", "tile_attribution": "site survey tiles"}
        assert admin.put(f"/api/v1/facilities/{facility}/basemap", json=tiles).status_code == 200
        try:
            with open_page(browser, served.page_url()) as page:
                _ready(page)
                expect(page.locator("img.leaflet-tile-loaded").first).to_be_visible()
                expect(page.locator(".leaflet-control-attribution")).to_contain_text("site survey tiles")
        finally:
            admin.put(f"/api/v1/facilities/{facility}/basemap", json={"tile_url": None})


def test_a_manager_sees_the_zones_read_only(served: Served, browser: Browser) -> None:
    with open_page(browser, served.page_url(served.manager_token)) as page:
        _ready(page)
        expect(page.locator(".zone-label", has_text=ZONE)).to_be_visible()
        expect(page.locator(".leaflet-pm-toolbar")).to_have_count(0)


def test_time_travel_shows_every_badge_at_the_instant_and_replays_a_track(served: Served, browser: Browser) -> None:
    """The slider, moved with the keyboard to minutes ago, shows the positions `/positions?at=`
    gives for that instant (audited); a selected badge's track replays and pauses."""
    with open_page(browser, served.page_url()) as page:
        _ready(page)
        live_lat = float(page.locator(f'.badge-icon[data-badge="{DEV}"]').get_attribute("data-lat") or "nan")
        page.locator("#time-mode").click()
        slider = page.locator("#time-slider")
        slider.focus()
        # A minute into the walk (200 m north in ~2.5 min, then standing): well south of its end.
        minutes_back = round((datetime.now(UTC) - served.walk_start).total_seconds() / 60 - 1)
        for _ in range(minutes_back):
            page.keyboard.press("ArrowRight")
        expect(page.locator("#time-label")).to_have_attribute("data-minutes-back", str(minutes_back))
        expect(page.locator("#time-label")).to_contain_text("1 badge(s)")
        marker = page.locator(f'.badge-icon[data-badge="{DEV}"]')
        shown_time = marker.get_attribute("data-time")
        shown_lat = float(marker.get_attribute("data-lat") or "nan")
        assert shown_lat < live_lat, (shown_lat, live_lat, minutes_back, served.walk_start)  # earlier on the walk north
        with served.admin() as admin:
            audit = [e for e in admin.get("/api/v1/audit", params={"action": "positions", "limit": 5}).json()["items"]]
            instant = datetime.fromisoformat(audit[0]["range_start"])
            answer = admin.get("/api/v1/positions", params={"at": instant.isoformat()}).json()["positions"]
        assert abs((datetime.now(UTC) - timedelta(minutes=minutes_back) - instant).total_seconds()) < 60
        assert answer[0]["time"].replace("+00:00", "Z")[:19] == (shown_time or "")[:19]
        assert abs(answer[0]["lat"] - shown_lat) < 1e-9

        page.locator("#badges tbody button").click()
        page.locator("#replay-speed").select_option("60")
        page.locator("#replay-play").click()
        expect(page.locator("#replay-play")).to_have_text("❚❚ pause")
        expect(page.locator("#replay-label")).to_contain_text(re.compile(r"\(\d+/\d+\)"))
        page.wait_for_timeout(1500)
        page.locator("#replay-play").click()
        expect(page.locator("#replay-play")).to_have_text("▶ resume")
        moved_lat = float(marker.get_attribute("data-lat") or "nan")
        assert moved_lat > shown_lat  # 90 s of walking north at 60x
        page.locator("#time-mode").click()  # back to live
        expect(page.locator("#time-controls")).to_be_hidden()
        expect(marker).to_have_attribute("data-lat", str(live_lat))


def test_the_page_fits_a_phone(served: Served, browser: Browser) -> None:
    """On a phone held upright: the map on top, the lists below, nothing wider than the screen."""
    with open_page(browser, served.page_url(), viewport=PHONE) as page:
        _ready(page)
        map_box = page.locator("#map").bounding_box()
        list_box = page.locator("#badges").bounding_box()
        assert map_box and list_box and map_box["width"] <= PHONE["width"]
        assert list_box["y"] >= map_box["y"] + map_box["height"]  # the lists below the map
        assert page.evaluate("document.documentElement.scrollWidth") <= PHONE["width"]
        expect(page.locator("#evacuate")).to_be_in_viewport()


def test_an_alarm_is_acknowledged_from_the_page_and_a_manager_is_told_it_may_not(
        served: Served, browser: Browser) -> None:
    """A manager's click is refused with a message and changes nothing; an admin's click
    acknowledges the alarm on the server, and the page shows it taken. Runs last: it acknowledges."""
    with open_page(browser, served.page_url(served.manager_token), expected_statuses={403}) as page:
        _ready(page)
        page.locator("#alerts button.ack").click()
        expect(page.locator("#ack-error")).to_contain_text("may not acknowledge")
        expect(page.locator("#alerts button.ack")).to_have_count(1)
    with served.admin() as admin:
        alarm = next(a for a in admin.get("/api/v1/alerts", params={"badge": DEV}).json()["items"]
                     if a["details"]["alarm"])
    assert alarm["acknowledged_at"] is None

    with open_page(browser, served.page_url()) as page:
        _ready(page)
        page.locator("#alerts button.ack").click()
        expect(page.locator("#alerts button.ack")).to_have_count(0)
        expect(page.locator("#alerts li.acked")).to_have_count(1)
    with served.admin() as admin:
        taken = next(a for a in admin.get("/api/v1/alerts", params={"badge": DEV}).json()["items"]
                     if a["id"] == alarm["id"])
    assert taken["acknowledged_at"] is not None and taken["acknowledged_by"] is not None
