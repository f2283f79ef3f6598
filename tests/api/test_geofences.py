"""``/api/v1/geofences`` over the real server: CRUD, strict polygon validation (422 naming the
rule), roles and facility scoping beyond the generic matrices; ``GET /api/v1/alerts`` parameters."""

from __future__ import annotations

from typing import Any

import pytest

from fusion.geodesy import LocalFrame
from tests.alert_walks import box
from tests.api.conftest import ORIGIN_A, Deployment

FRAME_A = LocalFrame(*ORIGIN_A)
SQUARE = box(FRAME_A, (200.0, 260.0), (200.0, 260.0))


def _ring(*points: tuple[float, float]) -> list[list[float]]:
    return [[lon, lat] for lon, lat in points]


BAD_POLYGONS: list[tuple[str, Any, str]] = [
    ("not an object", [1, 2], "dict"),
    ("a point", {"type": "Point", "coordinates": [0, 0]}, "must be 'Polygon'"),
    ("no rings", {"type": "Polygon", "coordinates": []}, "non-empty list"),
    ("open ring", {"type": "Polygon", "coordinates": [_ring((0, 0), (0.001, 0), (0.001, 0.001), (0, 0.001))]},
     "not closed"),
    ("three positions", {"type": "Polygon", "coordinates": [_ring((0, 0), (0.001, 0), (0, 0))]}, "at least 4"),
    ("latitude out of range", {"type": "Polygon", "coordinates": [_ring((0, 0), (0.001, 95), (0.001, 0.001), (0, 0))]},
     "latitude"),
    ("longitude out of range", {"type": "Polygon", "coordinates": [_ring((0, 0), (181, 0), (0.001, 0.001), (0, 0))]},
     "longitude"),
    ("string coordinate", {"type": "Polygon", "coordinates": [[[0, 0], ["x", 0], [0.001, 0.001], [0, 0]]]},
     "numbers"),
    ("bow tie", {"type": "Polygon", "coordinates": [_ring((0, 0), (0.002, 0.002), (0.002, 0), (0, 0.001), (0, 0))]},
     "intersects itself"),
    ("collinear", {"type": "Polygon", "coordinates": [_ring((0, 0), (0.001, 0), (0.002, 0), (0, 0))]}, "no area"),
    ("too large", {"type": "Polygon", "coordinates": [_ring((0, 0), (1, 0), (1, 1), (0, 0))]}, "km across"),
    ("too many vertices", {"type": "Polygon", "coordinates": [
        [[0.00001 * i, 0.0] for i in range(2500)] + [[0, 0.001], [0, 0]]]}, "at most 2000"),
    ("hole outside the shell", {"type": "Polygon", "coordinates": [
        _ring((0, 0), (0.01, 0), (0.01, 0.01), (0, 0.01), (0, 0)),
        _ring((0.02, 0.02), (0.021, 0.02), (0.021, 0.021), (0.02, 0.02))]}, "not inside the shell"),
    ("hole crossing the shell", {"type": "Polygon", "coordinates": [
        _ring((0, 0), (0.01, 0), (0.01, 0.01), (0, 0.01), (0, 0)),
        _ring((0.005, 0.005), (0.015, 0.005), (0.015, 0.006), (0.005, 0.005))]}, "intersect"),
]


@pytest.mark.parametrize(("label", "geometry", "reason"), BAD_POLYGONS, ids=[case[0] for case in BAD_POLYGONS])
def test_bad_polygons_are_422_with_the_reason(api: Deployment, label: str, geometry: Any, reason: str) -> None:
    with api.client("admin_a") as client:
        response = client.post("/api/v1/geofences", json={"name": label, "kind": "restricted", "geometry": geometry})
    assert response.status_code == 422, response.text
    assert reason in response.text, response.text


@pytest.mark.parametrize("body", [
    {"kind": "restricted", "geometry": SQUARE},
    {"name": "", "kind": "restricted", "geometry": SQUARE},
    {"name": "   ", "kind": "restricted", "geometry": SQUARE},
    {"name": "x" * 201, "kind": "restricted", "geometry": SQUARE},
    {"name": "bell\x07", "kind": "restricted", "geometry": SQUARE},
    {"name": "z", "kind": "forbidden", "geometry": SQUARE},
    {"name": "z", "kind": "restricted"},
    {"name": "z", "kind": "restricted", "geometry": SQUARE, "colour": "red"},
])
def test_bad_bodies_are_422(api: Deployment, body: dict[str, Any]) -> None:
    with api.client("admin_a") as client:
        assert client.post("/api/v1/geofences", json=body).status_code == 422


def test_crud_round_trip_with_a_hole(api: Deployment) -> None:
    shell = box(FRAME_A, (300.0, 400.0), (300.0, 400.0))["coordinates"][0]
    hole = box(FRAME_A, (330.0, 370.0), (330.0, 370.0))["coordinates"][0]
    geometry = {"type": "Polygon", "coordinates": [shell, hole]}
    with api.client("admin_a") as admin, api.client("manager_a") as manager:
        created = admin.post("/api/v1/geofences", json={"name": "yard", "kind": "permitted", "geometry": geometry})
        assert created.status_code == 201, created.text
        fence = created.json()
        assert fence["facility_id"] == api.facility_a and fence["kind"] == "permitted"
        assert fence["geometry"]["coordinates"] == geometry["coordinates"]
        fence_id = fence["id"]
        assert manager.get(f"/api/v1/geofences/{fence_id}").json() == fence
        assert fence_id in [f["id"] for f in manager.get("/api/v1/geofences", params={"kind": "permitted"}).json()]
        assert fence_id not in [f["id"] for f in manager.get("/api/v1/geofences", params={"kind": "restricted"}).json()]
        assert manager.put(f"/api/v1/geofences/{fence_id}", json={"name": "x", "kind": "permitted",
                                                                  "geometry": SQUARE}).status_code == 403
        replaced = admin.put(f"/api/v1/geofences/{fence_id}", json={"name": "yard 2", "kind": "restricted",
                                                                    "geometry": SQUARE})
        assert replaced.status_code == 200, replaced.text
        assert replaced.json()["name"] == "yard 2" and replaced.json()["geometry"] == SQUARE
        assert replaced.json()["updated_at"] >= fence["updated_at"]
        bad = admin.put(f"/api/v1/geofences/{fence_id}", json={"name": "y", "kind": "restricted",
                                                              "geometry": {"type": "Polygon", "coordinates": [[]]}})
        assert bad.status_code == 422
        assert manager.delete(f"/api/v1/geofences/{fence_id}").status_code == 403
        assert admin.delete(f"/api/v1/geofences/{fence_id}").status_code == 200
        assert admin.get(f"/api/v1/geofences/{fence_id}").status_code == 404
        assert admin.delete(f"/api/v1/geofences/{fence_id}").status_code == 404


def test_operators_name_the_facility_and_admins_cannot_write_another(api: Deployment) -> None:
    body = {"name": "op zone", "kind": "restricted", "geometry": SQUARE}
    with api.client("operator") as operator, api.client("admin_a") as admin:
        assert operator.post("/api/v1/geofences", json=body).status_code == 400
        assert operator.post("/api/v1/geofences", json={**body, "facility_id": 999999}).status_code == 404
        created = operator.post("/api/v1/geofences", json={**body, "facility_id": api.facility_b})
        assert created.status_code == 201 and created.json()["facility_id"] == api.facility_b
        assert admin.post("/api/v1/geofences", json={**body, "facility_id": api.facility_b}).status_code == 404
        assert admin.get(f"/api/v1/geofences/{created.json()['id']}").status_code == 404
        moved = operator.put(f"/api/v1/geofences/{created.json()['id']}", json={**body, "facility_id": api.facility_a})
        assert moved.status_code == 400
        assert operator.delete(f"/api/v1/geofences/{created.json()['id']}").status_code == 200


@pytest.mark.parametrize("params", [
    {"type": "fire"}, {"badge": "xyz"}, {"since": "yesterday"}, {"since": "1900-01-01T00:00:00Z"},
    {"limit": 0}, {"limit": 100000}, {"cursor": -1}, {"facility": 0},
])
def test_alert_list_parameters_are_validated(api: Deployment, params: dict[str, Any]) -> None:
    with api.client("manager_a") as client:
        assert client.get("/api/v1/alerts", params=params).status_code == 422


def test_alert_list_filters_and_pages_newest_first(api: Deployment) -> None:
    with api.client("operator") as client:
        every = client.get("/api/v1/alerts", params={"limit": 1000}).json()["items"]
        assert every and [a["id"] for a in every] == sorted((a["id"] for a in every), reverse=True)
        first = every[0]
        assert set(first) >= {"id", "type", "badge", "geofence", "time", "created_at", "details", "facility_id"}
        pages, cursor = [], None
        while True:
            page = client.get("/api/v1/alerts", params={"limit": 2, **({"cursor": cursor} if cursor else {})}).json()
            pages.extend(page["items"])
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert pages == every
        badge = first["badge"]
        only = client.get("/api/v1/alerts", params={"badge": badge.upper(), "limit": 1000}).json()["items"]
        assert only and {a["badge"] for a in only} == {badge}
        enters = client.get("/api/v1/alerts", params={"type": "geofence_enter", "limit": 1000}).json()["items"]
        assert enters and {a["type"] for a in enters} == {"geofence_enter"}
        assert all(a["geofence"] in api.geofences.values() for a in enters)
        latest = max(a["time"] for a in every)
        since = client.get("/api/v1/alerts", params={"since": latest, "limit": 1000}).json()["items"]
        assert since and all(a["time"] >= latest for a in since)
        narrowed = client.get("/api/v1/alerts", params={"facility": api.facility_b, "limit": 1000}).json()["items"]
        assert narrowed and {a["facility_id"] for a in narrowed} == {api.facility_b}
