"""A seeded deployment for the API tests: a real server on loopback, two facilities, keys of
every role in each, and badges whose tracks came through the real ingest path.

Seeding goes through ``app.state.pipeline`` (the real Pipeline) with ``NetworkUplink`` records whose
payloads are the simulator's uplinks encoded by ``ingest.codec``: the database holds exactly
what ingestion would have stored. One deployment per backend per test session (seeding is the
slow part); tests that change things create their own objects.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.settings import Settings
from fusion.geodesy import LocalFrame
from ingest.messages import NetworkUplink
from tests.alert_walks import box
from tests.conftest import BACKENDS, backend_database
from tests.live_server import live_server

ORIGIN_A = (-23.5614, -46.6559)  # default facility (BADGETRACK_ORIGIN)
ORIGIN_B = (-22.9068, -43.1729)
OPERATOR_TOKEN = "operator-bootstrap-secret-for-tests"
ADMIN_TOKEN = "admin-bootstrap-secret-for-tests"
INGEST_TOKEN = "ingest-bootstrap-secret-for-tests"
WALK_S = 900.0  # badge seconds of each seeded walk
WALK_AGO_S = 3 * 3600  # walks start this long before now (inside the default 24 h track range)


@dataclass
class Deployment:
    base_url: str
    app: Any
    settings: Settings
    database_url: str
    backend: str
    facility_a: int
    facility_b: int
    tokens: dict[str, str] = field(default_factory=dict)  # operator, admin_a, manager_a, ingest_a, admin_b, ...
    key_ids: dict[str, int] = field(default_factory=dict)
    badges: dict[str, list[str]] = field(default_factory=dict)  # "a"/"b" -> DevEUIs
    geofences: dict[str, int] = field(default_factory=dict)  # "a"/"b" -> a restricted zone's id
    walk_start_s: float = 0.0

    def client(self, who: str | None = None, token: str | None = None) -> httpx.Client:
        headers = {}
        if who is not None:
            token = self.tokens[who]
        if token is not None:
            headers["Authorization"] = f"Bearer {token}"
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=30.0)

    def operations(self) -> list[tuple[str, str, dict[str, Any]]]:
        """Every (method, path, operation) the served OpenAPI document publishes."""
        document = httpx.get(f"{self.base_url}/openapi.json").json()
        return [
            (method, path, operation)
            for path, item in document["paths"].items()
            for method, operation in item.items()
            if method in {"get", "post", "put", "patch", "delete"}
        ]


def simulated_messages(
    dev_eui: str, application_id: str, origin: tuple[float, float], *, seed: int, start_time_s: int,
    duration_s: float = WALK_S,
) -> list[NetworkUplink]:
    """The uplinks of one simulated walk as The Things Stack would deliver them (in order)."""
    from fusion.simulator import fleet_scenario, simulate
    from ingest.codec import encode_uplink

    frame = LocalFrame(*origin)
    walk = simulate(fleet_scenario(seed, duration_s), seed, start_time_s=start_time_s, frame=frame)
    messages = []
    for f_cnt, uplink in enumerate(walk.uplinks):
        received_at = datetime.fromtimestamp(uplink.end_s + 1.5, UTC)
        messages.append(
            NetworkUplink(
                network="ttn", dev_eui=dev_eui, application_id=application_id, f_cnt=f_cnt, f_port=1,
                payload=encode_uplink(uplink), received_at=received_at, raw={"seeded": True, "f_cnt": f_cnt},
            )
        )
    return messages


def broken_message(dev_eui: str, application_id: str, received_at: datetime) -> NetworkUplink:
    """An uplink whose payload does not decode (unknown protocol version)."""
    return NetworkUplink(
        network="ttn", dev_eui=dev_eui, application_id=application_id, f_cnt=9999, f_port=1,
        payload=bytes.fromhex("ff00"), received_at=received_at, raw={"broken": True},
    )


def make_settings(database_url: str, **overrides: Any) -> Settings:
    values: dict[str, Any] = {
        "DATABASE_URL": database_url,
        "BADGETRACK_OPERATOR_TOKEN": OPERATOR_TOKEN,
        "BADGETRACK_ADMIN_TOKEN": ADMIN_TOKEN,
        "BADGETRACK_INGEST_TOKEN": INGEST_TOKEN,
        "BADGETRACK_ORIGIN": f"{ORIGIN_A[0]},{ORIGIN_A[1]}",
        "BADGETRACK_RETENTION_INTERVAL_S": 0,  # the retention tests run it explicitly
        "BADGETRACK_OFFLINE_CHECK_INTERVAL_S": 0,  # so does the offline test (app/alerts/offline.py)
        # A database that answers, however slowly on a loaded CI machine, is not an outage: the
        # deadline still fires at 0.4 s, but its probe waits up to 10 s (tests/ops test outages).
        "BADGETRACK_INGEST_PROBE_S": 10,
    }
    values.update(overrides)
    return Settings(_env_file=None, **values)  # type: ignore[call-arg]


def create_key(client: httpx.Client, role: str, name: str, facility_id: int | None = None) -> tuple[int, str]:
    """A key created over the API by ``client``'s key: (id, token)."""
    body: dict[str, Any] = {"role": role, "name": name}
    if facility_id is not None:
        body["facility_id"] = facility_id
    response = client.post("/api/v1/keys", json=body)
    assert response.status_code == 201, response.text
    return response.json()["id"], response.json()["token"]


@pytest.fixture(scope="session", params=BACKENDS)
def api(request: pytest.FixtureRequest) -> Iterator[Deployment]:
    from app.api.app import create_app
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-api-") as tmp:
        with backend_database(request.param, Path(tmp)) as database_url:
            upgrade(database_url)
            settings = make_settings(database_url)
            app = create_app(settings)
            with live_server(app) as base_url:
                yield _seed(app, settings, base_url, database_url, request.param)


def two_facilities(operator: httpx.Client, app: Any, name_b: str) -> tuple[int, int]:
    """Facility A = the default facility, mapped from application ``app-a``; facility B a new one
    (origin ORIGIN_B, application ``app-b``). Returns their ids."""
    facility_a = app.state.default_facility_id
    created = operator.post(
        "/api/v1/facilities",
        json={"name": name_b, "origin": {"lat": ORIGIN_B[0], "lon": ORIGIN_B[1]},
              "timezone": "America/Sao_Paulo", "applications": ["app-b"]},
    )
    assert created.status_code == 201, created.text
    mapped = operator.put(f"/api/v1/facilities/{facility_a}", json={"applications": ["app-a"]})
    assert mapped.status_code == 200, mapped.text
    return facility_a, created.json()["id"]


def _seed(app: Any, settings: Settings, base_url: str, database_url: str, backend: str) -> Deployment:
    operator = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=30)
    admin_a = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}, timeout=30)
    facility_a, facility_b = two_facilities(operator, app, "facility-b")

    deployment = Deployment(base_url, app, settings, database_url, backend, facility_a, facility_b)
    deployment.tokens = {"operator": OPERATOR_TOKEN, "admin_a": ADMIN_TOKEN, "ingest_a": INGEST_TOKEN}
    for name, client, role, facility in [
        ("manager_a", admin_a, "manager", None),
        ("admin_b", operator, "admin", facility_b),
        ("manager_b", operator, "manager", facility_b),
        ("ingest_b", operator, "ingest", facility_b),
        ("revoked", operator, "admin", facility_a),
    ]:
        key_id, token = create_key(client, role, f"test-{name}", facility)
        deployment.tokens[name], deployment.key_ids[name] = token, key_id
    assert operator.delete(f"/api/v1/keys/{deployment.key_ids['revoked']}").status_code == 200

    # A restricted zone in each facility, where the seeded walks go (+-150 m around the origin):
    # they raise geofence alerts of both facilities.
    for letter, origin in (("a", ORIGIN_A), ("b", ORIGIN_B)):
        with deployment.client(f"admin_{letter}") as client:
            created = client.post("/api/v1/geofences", json={
                "name": f"zone {letter}", "kind": "restricted",
                "geometry": box(LocalFrame(*origin), (-60.0, 60.0), (-60.0, 60.0))})
            assert created.status_code == 201, created.text
            deployment.geofences[letter] = created.json()["id"]

    now_s = int(datetime.now(UTC).timestamp())
    deployment.walk_start_s = now_s - WALK_AGO_S
    pipeline = app.state.pipeline
    deployment.badges = {"a": ["a0000000000000a1", "a0000000000000a2"], "b": ["b0000000000000b1", "b0000000000000b2"]}
    for letter, application, origin in (("a", "app-a", ORIGIN_A), ("b", "app-b", ORIGIN_B)):
        for index, dev_eui in enumerate(deployment.badges[letter]):
            seed = (1 if letter == "a" else 11) + index
            messages = simulated_messages(dev_eui, application, origin, seed=seed, start_time_s=deployment.walk_start_s)
            for message in messages:
                outcome = pipeline.ingest(message)
                assert outcome.status == "processed", (outcome.status, outcome.error)
        broken = pipeline.ingest(broken_message(deployment.badges[letter][0], application, datetime.now(UTC)))
        assert broken.status == "decode_error"
    operator.close()
    admin_a.close()
    return deployment
