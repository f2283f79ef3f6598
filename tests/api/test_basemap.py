"""A facility's basemap on the real server (both databases): the tile server setting and the
site plan upload (PNG or JPEG as the request body, georeferenced by its corners), read back as
uploaded; bad input is a clear 4xx; managers read, admins write, another facility is 404."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from app.cli.site_plan import SIZE_PX, site_plan_png
from tests.api.test_live import LiveDeployment, two_facility_deployment
from tests.conftest import BACKENDS

CORNERS = {"south": -23.5630, "west": -46.6575, "north": -23.5598, "east": -46.6543}
JPEG = b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + bytes(64)


@pytest.fixture(scope="module", params=BACKENDS)
def deployment(request: pytest.FixtureRequest) -> Iterator[LiveDeployment]:
    with two_facility_deployment(request.param, "bt-basemap-") as deployment:
        yield deployment


def _client(deployment: LiveDeployment, token: str) -> httpx.Client:
    return httpx.Client(base_url=deployment.base_url, headers={"Authorization": f"Bearer {deployment.tokens[token]}"},
                        timeout=30)


def test_a_site_plan_is_stored_as_uploaded_and_read_back_with_its_corners(deployment: LiveDeployment) -> None:
    a = deployment.facility_a
    png = site_plan_png()
    assert png.startswith(b"\x89PNG") and int.from_bytes(png[16:20], "big") == SIZE_PX  # IHDR width
    with _client(deployment, "admin_a") as admin, _client(deployment, "manager_a") as manager, \
            _client(deployment, "manager_b") as manager_b:
        assert manager.get(f"/api/v1/facilities/{a}/basemap").json() == {
            "tile_url": None, "tile_attribution": None, "site_plan": None}  # a plain background
        assert manager.get(f"/api/v1/facilities/{a}/site-plan").status_code == 404
        url = f"/api/v1/facilities/{a}/site-plan"
        png_headers = {"Content-Type": "image/png"}
        assert manager.put(url, params=CORNERS, content=png, headers=png_headers).status_code == 403
        stored = admin.put(url, params=CORNERS, content=png, headers=png_headers)
        assert stored.status_code == 200, stored.text
        plan = stored.json()["site_plan"]
        assert {k: plan[k] for k in CORNERS} == CORNERS
        assert plan["bytes"] == len(png) and plan["content_type"] == "image/png"
        image = manager.get(url)
        assert image.status_code == 200 and image.content == png and image.headers["content-type"] == "image/png"
        assert manager_b.get(url).status_code == 404  # another facility's
        assert manager_b.get(f"/api/v1/facilities/{a}/basemap").status_code == 404

        # The file's own bytes decide its type, whatever header came with it.
        as_jpeg = admin.put(url, params=CORNERS, content=JPEG, headers=png_headers).json()
        assert as_jpeg["site_plan"]["content_type"] == "image/jpeg"
        for params, body, status in [
            (CORNERS, b"GIF89a" + bytes(32), 415),  # not a PNG or JPEG
            (CORNERS, b"", 415),
            ({**CORNERS, "north": CORNERS["south"]}, png, 400),  # no area
            ({**CORNERS, "east": CORNERS["west"] + 1.0}, png, 400),  # a country, not a site
            ({**CORNERS, "north": 91.0}, png, 422),
            ({k: v for k, v in CORNERS.items() if k != "west"}, png, 422),
        ]:
            response = admin.put(url, params=params, content=body, headers=png_headers)
            assert response.status_code == status, (params, body[:8], response.text)
        assert admin.put(url, params=CORNERS, content=b"\x89PNG\r\n\x1a\n" + bytes(9 * 1024 * 1024),
                         headers=png_headers).status_code == 413
        # Larger than the API's general body cap (BADGETRACK_MAX_BODY_BYTES), within the plan's own.
        big = b"\x89PNG\r\n\x1a\n" + bytes(3 * 1024 * 1024)
        assert len(big) > deployment.app.state.settings.max_body_bytes
        assert admin.put(url, params=CORNERS, content=big, headers=png_headers).json()["site_plan"]["bytes"] == len(big)
        assert admin.put(url, params=CORNERS, content=JPEG, headers=png_headers).status_code == 200
        assert manager.get(url).content == JPEG  # the refused uploads changed nothing

        tiles = {"tile_url": "https://tiles.site.example/{z}/{x}/{y}.png", "tile_attribution": "© site survey"}
        assert manager.put(f"/api/v1/facilities/{a}/basemap", json=tiles).status_code == 403
        basemap = admin.put(f"/api/v1/facilities/{a}/basemap", json=tiles).json()
        assert basemap["tile_url"] == tiles["tile_url"] and basemap["site_plan"]["content_type"] == "image/jpeg"
        for bad in ({"tile_url": "https://tiles.site.example/{z}/{x}.png"}, {"tile_url": "ftp://x/{z}/{x}/{y}"},
                    {"tile_url": None, "extra": 1}):
            assert admin.put(f"/api/v1/facilities/{a}/basemap", json=bad).status_code == 422, bad

        assert admin.delete(url).status_code == 204
        assert admin.delete(url).status_code == 404
        assert manager.get(f"/api/v1/facilities/{a}/basemap").json() == {**tiles, "site_plan": None}
