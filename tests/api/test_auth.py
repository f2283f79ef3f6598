"""401/403 matrix over every operation of the OpenAPI document, for each kind of caller.

The expected roles come from two places: the ``x-roles`` each operation publishes (a route
without ``require_role`` has none and fails here), and a pinned policy for the routes of
CONTRACT.md, so that the published roles themselves are checked against the contract.
"""

from __future__ import annotations

import re
from typing import Any

import httpx

from tests.api.conftest import Deployment

# CONTRACT.md "Roles and facilities" and issue #4, as this API implements them.
PINNED_POLICY: dict[tuple[str, str], set[str]] = {
    ("get", "/api/v1/badges"): {"operator", "admin", "manager"},
    ("get", "/api/v1/badges/{dev_eui}"): {"operator", "admin", "manager"},
    ("put", "/api/v1/badges/{dev_eui}"): {"operator", "admin"},
    ("delete", "/api/v1/badges/{dev_eui}"): {"operator"},
    ("get", "/api/v1/badges/{dev_eui}/track"): {"operator", "admin", "manager"},
    ("get", "/api/v1/positions"): {"operator", "admin", "manager"},
    ("get", "/api/v1/uplinks"): {"operator", "admin"},
    ("get", "/api/v1/facilities"): {"operator", "admin", "manager"},
    ("post", "/api/v1/facilities"): {"operator"},
    ("get", "/api/v1/facilities/{facility_id}"): {"operator", "admin", "manager"},
    ("put", "/api/v1/facilities/{facility_id}"): {"operator"},
    ("delete", "/api/v1/facilities/{facility_id}"): {"operator"},
    ("get", "/api/v1/keys"): {"operator", "admin"},
    ("post", "/api/v1/keys"): {"operator", "admin"},
    ("delete", "/api/v1/keys/{key_id}"): {"operator", "admin"},
    ("get", "/api/v1/audit"): {"operator", "admin"},
    ("get", "/api/v1/geofences"): {"operator", "admin", "manager"},
    ("post", "/api/v1/geofences"): {"operator", "admin"},
    ("get", "/api/v1/geofences/{geofence_id}"): {"operator", "admin", "manager"},
    ("put", "/api/v1/geofences/{geofence_id}"): {"operator", "admin"},
    ("delete", "/api/v1/geofences/{geofence_id}"): {"operator", "admin"},
    ("get", "/api/v1/alerts"): {"operator", "admin", "manager"},
    ("post", "/api/v1/alerts/{alert_id}/ack"): {"operator", "admin"},
    ("get", "/api/v1/subscriptions"): {"operator", "admin"},
    ("post", "/api/v1/subscriptions"): {"operator", "admin"},
    ("get", "/api/v1/subscriptions/{subscription_id}"): {"operator", "admin"},
    ("put", "/api/v1/subscriptions/{subscription_id}"): {"operator", "admin"},
    ("delete", "/api/v1/subscriptions/{subscription_id}"): {"operator", "admin"},
    ("post", "/api/v1/ingest/ttn"): {"ingest"},
    ("post", "/api/v1/ingest/chirpstack"): {"ingest"},
}

CALLERS = {"operator": "operator", "admin_a": "admin", "manager_a": "manager", "ingest_a": "ingest"}

# Path parameters that name nothing: an allowed caller gets 404 (or 422), never a side effect.
PLACEHOLDERS = {"dev_eui": "ffffffffffffff01", "facility_id": "999999", "key_id": "999999"}


def concrete(path: str) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: PLACEHOLDERS.get(m.group(1), "999999"), path)


def call(api: Deployment, method: str, path: str, token: str | None) -> httpx.Response:
    headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
    kwargs: dict[str, Any] = {"headers": headers}
    if method in {"post", "put", "patch"}:
        kwargs["json"] = {}
    with httpx.Client(base_url=api.base_url, timeout=30) as client:
        return client.request(method.upper(), concrete(path), **kwargs)


def test_every_operation_declares_roles_and_bearer_security(api: Deployment) -> None:
    missing = [(m, p) for m, p, op in api.operations() if not op.get("x-roles")]
    assert missing == [], f"operations without require_role: {missing}"
    unsecured = [(m, p) for m, p, op in api.operations() if {"bearer": []} not in op.get("security", [])]
    assert unsecured == []


def test_published_roles_match_the_contract(api: Deployment) -> None:
    published = {(m, p): set(op["x-roles"]) for m, p, op in api.operations()}
    for key, roles in PINNED_POLICY.items():
        assert key in published, f"{key} missing from the OpenAPI document"
        assert published[key] == roles, key


def test_401_without_wrong_or_revoked_key_on_every_operation(api: Deployment) -> None:
    failures = []
    for method, path, _ in api.operations():
        for label, token in [("none", None), ("wrong", "bt_00000000_not-a-key"), ("revoked", api.tokens["revoked"])]:
            response = call(api, method, path, token)
            if response.status_code != 401 or response.headers.get("www-authenticate") != "Bearer":
                failures.append((method, path, label, response.status_code))
    assert failures == []


def test_403_for_roles_that_may_not_act_and_never_for_those_that_may(api: Deployment) -> None:
    failures = []
    for method, path, operation in api.operations():
        allowed = set(operation["x-roles"])
        for who, role in CALLERS.items():
            response = call(api, method, path, api.tokens[who])
            if role in allowed:
                if response.status_code in (401, 403) or response.status_code >= 500:
                    failures.append((method, path, who, response.status_code, "should be allowed"))
            elif response.status_code != 403:
                failures.append((method, path, who, response.status_code, "should be 403"))
    assert failures == []


def test_facility_b_keys_are_authenticated_too(api: Deployment) -> None:
    for who in ("admin_b", "manager_b"):
        with api.client(who) as client:
            assert client.get("/api/v1/badges").status_code == 200
    with api.client("ingest_b") as client:
        assert client.get("/api/v1/badges").status_code == 403


def test_basic_scheme_and_malformed_header_are_401(api: Deployment) -> None:
    token = api.tokens["operator"]
    for header in (f"Basic {token}", "Bearer", token, f"Token {token}"):
        response = httpx.get(f"{api.base_url}/api/v1/badges", headers={"Authorization": header})
        assert response.status_code == 401, header
