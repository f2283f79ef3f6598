"""The control room (``/dashboard/``): static files that talk to the public API like any client.

A safety officer opening the demo's URL sees the fleet move over the site plan: zones, badges
with their 95 % circles, the alerts with an acknowledge button, the zone editor, the time slider
and the muster board of an evacuation. The page is plain HTML, CSS and ES modules with no build
step; its only third-party code is Leaflet and Leaflet-Geoman, their release files vendored in
``static/dashboard/vendor/`` with their licences, so it needs no network: tiles are drawn only
where a facility names its tile server, and without a basemap the map is a plain background.
It holds no secret: the API key is the user's, given in the URL fragment or a prompt.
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
