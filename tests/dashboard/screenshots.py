"""Regenerate the README's screenshots of the control room from a real ``badgetrack demo``:

    .venv/bin/python -m tests.dashboard.screenshots

The demo runs in a subprocess (its own SQLite file in a temporary folder, the fleet at 30x),
the page in Debian's Chromium through Playwright: the map over the demo's site plan with its
zones and walking badges, then Evacuate clicked and the muster board followed until half the
wearers reach the muster point, on a desktop and on a phone. Writes docs/img/*.png.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from playwright.sync_api import Page, expect

from tests.dashboard.browser import DESKTOP, PHONE, chromium, open_page
from tests.e2e.demo_run import running_demo

IMAGES = Path(__file__).resolve().parents[2] / "docs" / "img"


def _wait_for_fleet(page: Page, badges: int) -> None:
    expect(page.locator("#connection")).to_have_class("status open")
    expect(page.locator(".badge-icon")).to_have_count(badges, timeout=60_000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=IMAGES)
    parser.add_argument("--badges", type=int, default=8)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="bt-screenshots-") as tmp, \
            running_demo(Path(tmp), badges=args.badges, speed=30.0, duration_s=1800.0) as demo, chromium() as browser:
        with open_page(browser, demo.page_url, viewport=DESKTOP) as page:
            _wait_for_fleet(page, args.badges)
            time.sleep(8)  # trails grow
            page.locator("#badges tbody button").first.click()
            time.sleep(2)
            page.locator("#fit").click()  # selecting centred the badge: the whole site again
            time.sleep(1)
            page.screenshot(path=str(args.out / "live-map.png"))
            page.locator("#evacuate").click()
            expect(page.locator("#muster")).to_be_visible()
            # Half the wearers in: the board mid-evacuation.
            page.wait_for_function(f"document.querySelectorAll('#muster-board li.safe').length >= {args.badges // 2}",
                                   timeout=120_000)
            page.locator("#fit").click()
            time.sleep(1)
            page.screenshot(path=str(args.out / "muster-board.png"))
        with open_page(browser, demo.page_url, viewport=PHONE) as page:
            _wait_for_fleet(page, args.badges)
            expect(page.locator("#muster")).to_be_visible()
            time.sleep(2)
            page.screenshot(path=str(args.out / "control-room-phone.png"), full_page=False)
    for name in ("live-map.png", "muster-board.png", "control-room-phone.png"):
        print(args.out / name)


if __name__ == "__main__":
    main()
