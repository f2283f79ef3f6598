"""The page in a real browser: Playwright for Python driving Debian's Chromium
(``executable_path``, no browser download), one fresh context per page, every console error and
uncaught exception of the page's JavaScript collected so that a test fails on them."""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from playwright.sync_api import Browser, ConsoleMessage, Error, Page, sync_playwright

from tests.tools import require_tool

PHONE = {"width": 390, "height": 844}
DESKTOP = {"width": 1400, "height": 900}
# Chromium reports every 4xx answer as a console error. A test that drives a refusal (a
# manager's click, an invalid zone) names the statuses it expects; any other error fails it.
_REFUSED = re.compile(r"^Failed to load resource: the server responded with a status of (\d{3})")


@dataclass
class PageErrors:
    expected_statuses: set[int] = field(default_factory=set)
    errors: list[str] = field(default_factory=list)

    def console(self, message: ConsoleMessage) -> None:
        if message.type != "error":
            return
        refused = _REFUSED.match(message.text)
        if refused and int(refused.group(1)) in self.expected_statuses:
            return
        self.errors.append(f"console: {message.text} ({message.location.get('url')})")

    def page_error(self, error: Error) -> None:
        self.errors.append(f"uncaught: {error.message}\n{error.stack}")


@contextmanager
def chromium() -> Iterator[Browser]:
    """Headless Chromium as root in a container (no sandbox, no GPU)."""
    executable = require_tool("chromium", "the dashboard in a browser")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=executable, headless=True, args=["--no-sandbox", "--disable-gpu", "--no-first-run"])
        try:
            yield browser
        finally:
            browser.close()


@contextmanager
def open_page(browser: Browser, url: str, *, viewport: dict[str, int] | None = None,
              expected_statuses: frozenset[int] | set[int] = frozenset(),
              accept_dialogs: bool = True) -> Iterator[Page]:
    """``url`` in a fresh context (its own sessionStorage); confirm() answered ``accept_dialogs``.
    On leaving, the page must have logged no error other than the expected refusals."""
    context = browser.new_context(viewport=viewport or DESKTOP, accept_downloads=True)  # type: ignore[arg-type]
    context.set_default_timeout(15_000)
    page = context.new_page()
    errors = PageErrors(set(expected_statuses))
    page.on("console", errors.console)
    page.on("pageerror", errors.page_error)
    page.on("dialog", lambda dialog: dialog.accept() if accept_dialogs else dialog.dismiss())
    try:
        page.goto(url)
        yield page
        assert not errors.errors, "\n".join(errors.errors)
    finally:
        for error in errors.errors:  # shown with a failure that came first (a timed-out expect)
            print(error)
        context.close()
