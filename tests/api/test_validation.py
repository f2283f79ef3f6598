"""Bad input gets a 4xx with a message, never a 500: times, ranges, badges, formats, bodies."""

from __future__ import annotations

from typing import Any

import pytest

from tests.api.conftest import Deployment

GOOD_BADGE = "a0000000000000a1"
TRACK = f"/api/v1/badges/{GOOD_BADGE}/track"

# (path, params, expected status, a word the message must contain)
QUERY_CASES: list[tuple[str, dict[str, Any], int, str]] = [
    (TRACK, {"start": "yesterday"}, 422, "datetime"),
    (TRACK, {"end": "2026-13-45T00:00:00Z"}, 422, "datetime"),
    (TRACK, {"start": "2026-01-02T00:00:00Z", "end": "2026-01-01T00:00:00Z"}, 400, "after"),
    (TRACK, {"start": "2026-01-01T00:00:00Z", "end": "2026-01-01T00:00:00Z"}, 400, "after"),
    (TRACK, {"start": "2026-01-01T00:00:00Z", "end": "2026-01-09T00:00:00Z"}, 400, "maximum"),
    (TRACK, {"start": "0001-01-01T00:00:00Z"}, 422, "1970"),
    (TRACK, {"end": "0001-01-01T00:00:00Z"}, 422, "1970"),
    (TRACK, {"end": "9999-12-31T23:59:59Z"}, 422, "2200"),
    (TRACK, {"start": "0001-01-01T00:00:00+14:00"}, 422, "range"),
    (TRACK, {"end": "1970-01-01T00:00:00Z"}, 200, ""),  # start = end - 24 h lies before 1970: fine
    (TRACK, {"start": "1970-01-01T00:00:00Z", "end": "1970-01-08T00:00:00Z"}, 200, ""),
    (TRACK, {"end": "2199-12-31T23:59:59Z"}, 200, ""),
    (TRACK, {"start": "2026-01-01T00:00:00", "end": "2026-01-02T00:00:00"}, 200, ""),  # no offset: UTC
    (TRACK, {"format": "kml"}, 422, "geojson"),
    (TRACK, {"smooth": "perhaps"}, 422, "bool"),
    ("/api/v1/badges/ffffffffffffff00/track", {}, 404, "badge"),
    ("/api/v1/badges/not-a-dev-eui/track", {}, 422, "pattern"),
    ("/api/v1/badges/ffffffffffffff00", {}, 404, "badge"),
    ("/api/v1/badges/a0000000000000a1ff", {}, 422, "pattern"),
    ("/api/v1/positions", {"bbox": "1,2,3"}, 400, "bbox"),
    ("/api/v1/positions", {"bbox": "a,b,c,d"}, 400, "numbers"),
    ("/api/v1/positions", {"bbox": "10,0,-10,1"}, 400, "range"),
    ("/api/v1/positions", {"bbox": "nan,0,1,1"}, 400, "finite"),
    ("/api/v1/positions", {"bbox": "-200,0,1,1"}, 400, "range"),
    ("/api/v1/positions", {"at": "noon"}, 422, "datetime"),
    ("/api/v1/positions", {"at": "0001-01-01T00:00:00Z"}, 422, "1970"),
    ("/api/v1/positions", {"at": "0001-01-01T00:00:00+14:00"}, 422, "range"),
    ("/api/v1/positions", {"at": "1970-01-01T00:00:00Z"}, 200, ""),
    ("/api/v1/uplinks", {"since": "0001-01-01T00:00:00+14:00"}, 422, "range"),
    ("/api/v1/audit", {"since": "9999-12-31T23:59:59-14:00"}, 422, "range"),
    ("/api/v1/uplinks", {"status": "exploded"}, 422, "decode_error"),
    ("/api/v1/uplinks", {"limit": 0}, 422, "greater"),
    ("/api/v1/uplinks", {"badge": "xyz"}, 422, "pattern"),
    ("/api/v1/uplinks", {"cursor": -1}, 422, "greater"),
    ("/api/v1/badges", {"limit": 100000}, 422, "less"),
    ("/api/v1/audit", {"since": "then"}, 422, "datetime"),
    ("/api/v1/facilities/0", {}, 422, "greater"),
    ("/api/v1/facilities/999999", {}, 404, "facility"),
]


@pytest.mark.parametrize(("path", "query", "status", "word"), QUERY_CASES)
def test_bad_queries_get_a_clear_4xx(api: Deployment, path: str, query: dict[str, Any], status: int, word: str) -> None:
    with api.client("operator") as client:
        response = client.get(path, params=query)
    assert response.status_code == status, response.text
    if status >= 400:
        assert word.lower() in response.text.lower(), response.text


BODY_CASES: list[tuple[str, str, Any, int]] = [
    ("put", f"/api/v1/badges/{GOOD_BADGE}", {"colour": "red"}, 422),
    ("put", f"/api/v1/badges/{GOOD_BADGE}", {"active": None}, 422),
    ("put", f"/api/v1/badges/{GOOD_BADGE}", {"display_name": "x" * 201}, 422),
    ("put", f"/api/v1/badges/{GOOD_BADGE}", [1, 2], 422),
    ("post", "/api/v1/facilities", {"name": "tz", "timezone": "Mars/Olympus_Mons"}, 422),
    ("post", "/api/v1/facilities", {"name": "lat", "origin": {"lat": 91, "lon": 0}}, 422),
    ("post", "/api/v1/facilities", {"name": "ret", "retention_days": 0}, 422),
    ("post", "/api/v1/facilities", {"name": "   "}, 422),
    ("post", "/api/v1/facilities", {"name": "apps", "applications": ["x", "x"]}, 422),
    ("post", "/api/v1/facilities", {"name": "default"}, 409),
    ("post", "/api/v1/facilities", {"name": "steal", "applications": ["app-b"]}, 409),
    ("put", "/api/v1/facilities/1", {"timezone": None}, 422),
    ("post", "/api/v1/keys", {"role": "superuser", "name": "x"}, 422),
    ("post", "/api/v1/keys", {"role": "manager", "name": ""}, 422),
    ("post", "/api/v1/keys", {"role": "manager", "name": "no facility"}, 400),
    ("post", "/api/v1/keys", {"role": "manager", "name": "x", "facility_id": 999999}, 404),
    ("post", "/api/v1/keys", {"role": "operator", "name": "x", "facility_id": 1}, 400),
    ("post", "/api/v1/keys", {"role": "manager", "name": "bootstrap:admin", "facility_id": 1}, 400),
]


@pytest.mark.parametrize(("method", "path", "body", "status"), BODY_CASES)
def test_bad_bodies_get_a_clear_4xx(api: Deployment, method: str, path: str, body: Any, status: int) -> None:
    with api.client("operator") as client:
        response = client.request(method.upper(), path, json=body)
    assert response.status_code == status, response.text
    assert response.json()["detail"]


def test_malformed_json_is_422_not_500(api: Deployment) -> None:
    with api.client("operator") as client:
        response = client.post(
            "/api/v1/facilities", content=b"{not json", headers={"Content-Type": "application/json"}
        )
    assert response.status_code == 422


def test_default_facility_cannot_be_deleted(api: Deployment) -> None:
    with api.client("operator") as client:
        response = client.delete(f"/api/v1/facilities/{api.facility_a}")
    assert response.status_code == 409


def test_origin_of_a_facility_with_filter_state_cannot_move(api: Deployment) -> None:
    with api.client("operator") as client:
        response = client.put(f"/api/v1/facilities/{api.facility_b}", json={"origin": {"lat": 0.0, "lon": 0.0}})
        assert response.status_code == 409 and "origin" in response.json()["detail"]
        unchanged = client.get(f"/api/v1/facilities/{api.facility_b}").json()["origin"]
        assert unchanged["lat"] != 0.0
