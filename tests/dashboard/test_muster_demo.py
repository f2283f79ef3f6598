"""The evacuation muster with the demo fleet, as on site: ``badgetrack demo`` in a subprocess,
its page in Chromium (Playwright, real clicks). The map opens on the demo's site plan with its
muster zone; Evacuate starts an evacuation, the simulated wearers walk to the muster point, and
the board follows a badge from in danger to safe; the board's statuses equal the API's; a click
on an entry shows that badge on the map; the record downloads as CSV; End closes it."""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, expect

from tests.dashboard.browser import chromium, open_page
from tests.e2e.demo_run import DemoRun, running_demo

BADGES = 4


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoRun]:
    with running_demo(tmp_path_factory.mktemp("demo"), badges=BADGES, speed=20.0, duration_s=1800.0) as run:
        yield run


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium() as launched:
        yield launched


def test_an_evacuation_is_started_from_the_page_and_followed_to_the_end(demo: DemoRun, browser: Browser) -> None:
    headers = {"Authorization": f"Bearer {demo.token}"}
    api = httpx.Client(base_url=f"{demo.base_url}/api/v1", headers=headers, timeout=30)
    with api, open_page(browser, demo.page_url) as page:
        expect(page.locator("#connection")).to_have_class("status open")
        expect(page.locator(".badge-icon")).to_have_count(BADGES, timeout=60_000)
        site_plan = page.locator("img.leaflet-image-layer")
        expect(site_plan).to_have_attribute("alt", "site plan of default")  # the demo's, drawn by app/cli/site_plan.py
        expect(page.locator(".zone-label", has_text="muster point")).to_be_visible()

        page.locator("#evacuate").click()
        expect(page.locator("#muster")).to_be_visible()
        board = page.locator("#muster-board li")
        expect(board).to_have_count(BADGES)
        evacuation_id = int(page.locator("#muster").get_attribute("data-evacuation") or "0")
        # A wearer heard on the way (in danger), then at the muster point (safe).
        in_danger = page.locator('#muster-board li[data-status="in_danger"]').first
        expect(in_danger).to_be_visible(timeout=60_000)
        walker = in_danger.get_attribute("data-badge")
        entry = page.locator(f'#muster-board li[data-badge="{walker}"]')
        expect(entry).to_contain_text("⚠ in danger")  # a word and an icon beside the colour
        expect(entry).to_have_attribute("data-status", "safe", timeout=90_000)
        expect(entry).to_contain_text("✔ safe")

        # The board as drawn equals the API's board of the same moment (the stream keeps it current).
        api_board = api.get(f"/evacuations/{evacuation_id}").json()
        page.wait_for_function(
            "want => [...document.querySelectorAll('#muster-board li')]"
            ".every(li => want[li.dataset.badge] === li.dataset.status)",
            arg={b["badge"]: b["status"] for b in api_board["badges"]}, timeout=15_000)
        counts = api_board["counts"]
        expect(page.locator("#muster-counts")).to_contain_text(f"{counts['safe']} safe")

        entry.locator("button").click()  # one click away on the map
        expect(page.locator(f'.badge-icon[data-badge="{walker}"]')).to_have_class(re.compile("selected"))
        expect(page.locator(f'#badges tbody tr[data-badge="{walker}"]')).to_have_class(re.compile("selected"))

        with page.expect_download() as download:
            page.locator("#muster-csv").click()
        rows = list(csv.DictReader(io.StringIO(Path(download.value.path()).read_text())))
        assert [r["status"] for r in rows if r["badge"] == walker][-1] == "safe", rows

        page.locator("#muster-end").click()
        expect(page.locator("#muster-elapsed")).to_contain_text("ended")
        expect(page.locator("#muster-end")).to_be_hidden()
    ended = httpx.get(f"{demo.base_url}/api/v1/evacuations/{evacuation_id}",
                      headers={"Authorization": f"Bearer {demo.token}"}, timeout=30).json()
    assert ended["ended_at"] is not None
