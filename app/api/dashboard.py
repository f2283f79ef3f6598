"""The live map (``/dashboard/``): static files that talk to the public API like any client.

A facility manager opening the demo's URL sees the fleet move: zones, badges with their 95 %
circles, the alerts with an acknowledge button, a badge's last half hour on click. The page is
plain HTML, CSS and ES modules with no build step and no third-party code (no map tiles
either: it draws in the facility's local metres, so it works on a site network without
internet). It holds no secret: the API key is the user's, given in the URL fragment or a prompt.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

DASHBOARD_DIR = Path(__file__).parent / "static" / "dashboard"
DASHBOARD_PATH = "/dashboard/"


def mount_dashboard(app: FastAPI) -> None:
    """Serve the page at ``/dashboard/`` and send ``/`` there."""
    app.mount(DASHBOARD_PATH.rstrip("/"), StaticFiles(directory=DASHBOARD_DIR, html=True), name="dashboard")

    @app.get("/", include_in_schema=False)
    def home() -> RedirectResponse:
        return RedirectResponse(DASHBOARD_PATH)
