"""Facility isolation matrix: two facilities, every operation, each facility-bound key.

An object of the other facility (badge, its track, the facility itself, its keys) answers 404,
never 403 and never its data; lists never contain the other facility's objects; an explicit
``?facility=`` naming the other facility is 404. Operators see both.
"""

from __future__ import annotations

import re
from typing import Any

from tests.api.conftest import Deployment

# Valid bodies, so that the request reaches the handler (body validation precedes the lookup).
BODIES: dict[tuple[str, str], Any] = {
    ("put", "/api/v1/badges/{dev_eui}"): {"wearer": "should never be written"},
    ("post", "/api/v1/badges/{dev_eui}/downlink"): {"commands": [{"cmd": "fix_now"}]},
    ("put", "/api/v1/facilities/{facility_id}"): {"accuracy_target_m": 12.0},
    ("put", "/api/v1/subscriptions/{subscription_id}"): {"active": False},
    ("put", "/api/v1/geofences/{geofence_id}"): {
        "name": "should never be written", "kind": "permitted",
        "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [0.001, 0], [0.001, 0.001], [0, 0]]]}},
    ("put", "/api/v1/facilities/{facility_id}/basemap"): {"tile_url": None},
}
# Valid query parameters, for the same reason.
PARAMS: dict[tuple[str, str], dict[str, float]] = {
    ("put", "/api/v1/facilities/{facility_id}/site-plan"): {"south": 0.0, "west": 0.0, "north": 0.001, "east": 0.001},
}

FACILITY_KEYS = {"a": ["admin_a", "manager_a"], "b": ["admin_b", "manager_b"]}


_SUBSCRIPTIONS: dict[tuple[str, str], int] = {}  # (base_url, letter) -> a subscription of that facility


def _subscription_of(api: Deployment, letter: str) -> int:
    """A webhook subscription of facility ``letter`` (created once per deployment)."""
    key = (api.base_url, letter)
    if key not in _SUBSCRIPTIONS:
        with api.client(f"admin_{letter}") as client:
            response = client.post("/api/v1/subscriptions", json={
                "url": "https://hooks.example.com/isolation", "secret": "isolation-secret-0123456789"})
            assert response.status_code == 201, response.text
            _SUBSCRIPTIONS[key] = response.json()["id"]
    return _SUBSCRIPTIONS[key]


def _alert_of(api: Deployment, letter: str) -> int:
    """An alert of facility ``letter`` (the seeded walks cross each facility's restricted zone)."""
    facility = api.facility_a if letter == "a" else api.facility_b
    with api.client("operator") as client:
        items = client.get("/api/v1/alerts", params={"facility": facility, "limit": 1}).json()["items"]
    assert items, f"facility {letter} has no alert"
    return int(items[0]["id"])


_EVACUATIONS: dict[tuple[str, str], int] = {}  # (base_url, letter) -> an evacuation of that facility


def _evacuation_of(api: Deployment, letter: str) -> int:
    """An evacuation of facility ``letter`` (started once per deployment; the seeded badges have no
    downlink route, so nobody is actually told)."""
    key = (api.base_url, letter)
    if key not in _EVACUATIONS:
        facility = api.facility_a if letter == "a" else api.facility_b
        with api.client("operator") as client:
            response = client.post(f"/api/v1/facilities/{facility}/evacuate")
            assert response.status_code == 200, response.text
            _EVACUATIONS[key] = response.json()["evacuation_id"]
    return _EVACUATIONS[key]


def _objects_of(api: Deployment, letter: str) -> dict[str, str]:
    return {
        "evacuation_id": str(_evacuation_of(api, letter)),
        "alert_id": str(_alert_of(api, letter)),
        "subscription_id": str(_subscription_of(api, letter)),
        "dev_eui": api.badges[letter][0].upper(),  # case-insensitive lookup must not bypass scoping
        "facility_id": str(api.facility_a if letter == "a" else api.facility_b),
        "key_id": str(api.key_ids[f"manager_{letter}"]),
        "geofence_id": str(api.geofences[letter]),
    }


def test_objects_of_the_other_facility_are_404_on_every_operation(api: Deployment) -> None:
    failures = []
    checked = 0
    for method, path, operation in api.operations():
        names = re.findall(r"\{(\w+)\}", path)
        if not names:
            continue
        for own, other in (("a", "b"), ("b", "a")):
            objects = _objects_of(api, other)
            unknown = [name for name in names if name not in objects]
            assert not unknown, f"{method} {path}: add its path parameters {unknown} to this matrix"
            url = re.sub(r"\{(\w+)\}", lambda m, objects=objects: objects[m.group(1)], path)
            for who in FACILITY_KEYS[own]:
                role = who.split("_")[0]
                if role not in operation["x-roles"]:
                    continue  # 403 for every object alike: leaks nothing (test_auth covers it)
                with api.client(who) as client:
                    response = client.request(method.upper(), url, json=BODIES.get((method, path)),
                                              params=PARAMS.get((method, path)))
                checked += 1
                if response.status_code != 404:
                    failures.append((method, url, who, response.status_code, response.text[:120]))
    assert checked >= 10
    assert failures == []


def test_badge_writes_of_the_other_facility_changed_nothing(api: Deployment) -> None:
    with api.client("operator") as client:
        for letter in ("a", "b"):
            badge = client.get(f"/api/v1/badges/{api.badges[letter][0]}").json()
            assert badge["wearer"] != "should never be written"
            fence = client.get(f"/api/v1/geofences/{api.geofences[letter]}").json()
            assert fence["name"] == f"zone {letter}" and fence["kind"] == "restricted"


def test_lists_contain_only_the_own_facility(api: Deployment) -> None:
    for letter, facility in (("a", api.facility_a), ("b", api.facility_b)):
        own = set(api.badges[letter])
        for who in FACILITY_KEYS[letter]:
            with api.client(who) as client:
                badges = client.get("/api/v1/badges").json()
                assert {badge["dev_eui"] for badge in badges} == own
                assert {badge["facility_id"] for badge in badges} == {facility}
                positions = client.get("/api/v1/positions").json()["positions"]
                assert positions and {p["badge"] for p in positions} <= own
                facilities = client.get("/api/v1/facilities").json()
                assert [f["id"] for f in facilities] == [facility]
                fences = client.get("/api/v1/geofences").json()
                assert [f["id"] for f in fences] == [api.geofences[letter]]
                listed = client.get("/api/v1/alerts", params={"limit": 1000}).json()["items"]
                assert listed and {a["badge"] for a in listed} <= own
                assert {a["facility_id"] for a in listed} == {facility}
        with api.client(f"admin_{letter}") as client:
            uplinks = client.get("/api/v1/uplinks", params={"limit": 1000}).json()["items"]
            assert uplinks and {u["badge"] for u in uplinks} <= own
            keys = client.get("/api/v1/keys").json()
            assert keys and {k["facility_id"] for k in keys} == {facility}
            _subscription_of(api, letter)
            subscriptions = client.get("/api/v1/subscriptions").json()
            assert subscriptions and {s["facility_id"] for s in subscriptions} == {facility}
            audit = client.get("/api/v1/audit").json()["items"]
            assert {entry["facility_id"] for entry in audit} <= {facility}


def test_explicit_filter_for_the_other_facility_is_404(api: Deployment) -> None:
    for own, other_id in (("a", api.facility_b), ("b", api.facility_a)):
        with api.client(f"admin_{own}") as client:
            for path in ("/api/v1/badges", "/api/v1/positions", "/api/v1/uplinks", "/api/v1/keys", "/api/v1/audit",
                         "/api/v1/geofences", "/api/v1/alerts", "/api/v1/subscriptions"):
                response = client.get(path, params={"facility": other_id})
                assert response.status_code == 404, (own, path, response.status_code)


def test_other_facility_badge_in_query_filters_reveals_nothing(api: Deployment) -> None:
    with api.client("admin_a") as client:
        for path in ("/api/v1/uplinks", "/api/v1/alerts"):
            response = client.get(path, params={"badge": api.badges["b"][0]})
            assert response.status_code == 200 and response.json()["items"] == [], path


def test_operator_sees_both_facilities_and_can_narrow(api: Deployment) -> None:
    with api.client("operator") as client:
        every = {badge["dev_eui"] for badge in client.get("/api/v1/badges").json()}
        assert set(api.badges["a"]) | set(api.badges["b"]) <= every
        listed_b = client.get("/api/v1/badges", params={"facility": api.facility_b}).json()
        only_b = {badge["dev_eui"] for badge in listed_b}
        assert only_b == set(api.badges["b"])
        track = client.get(f"/api/v1/badges/{api.badges['b'][0]}/track")
        assert track.status_code == 200 and track.json()["features"]


def test_admin_cannot_create_keys_for_the_other_facility(api: Deployment) -> None:
    with api.client("admin_a") as client:
        response = client.post("/api/v1/keys", json={"role": "manager", "name": "x", "facility_id": api.facility_b})
        assert response.status_code == 404
        response = client.post("/api/v1/keys", json={"role": "operator", "name": "x"})
        assert response.status_code == 403
