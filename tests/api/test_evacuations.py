"""Evacuations on the real server (both databases): ``POST /facilities/{id}/evacuate`` starts one,
``GET /evacuations/{id}`` gives each active badge's muster status, ``muster`` messages stream it
on ``/api/v1/live``, ``POST /evacuations/{id}/end`` closes it and ``/csv`` exports the record.

The statuses are crossed against what the stored tracks say: each badge's newest track point
and its 95 % radius tested against the muster zone's rectangle in local metres (not through the
server's polygon code), and whether it was heard since the start."""

from __future__ import annotations

import csv
import io
import json
import time
from collections.abc import Iterator
from datetime import UTC, datetime

import httpx
import pytest
from websockets.sync.client import connect

from app.alerts.geometry import local_rectangle
from fusion.geodesy import LocalFrame
from fusion.uplink import Fix, Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.api.conftest import ORIGIN_A
from tests.api.test_live import TTN, LiveDeployment, _eui, two_facility_deployment
from tests.conftest import BACKENDS

MUSTER_NORTH_M = (200.0, 260.0)
MUSTER_EAST_M = (-30.0, 30.0)
FRAME = LocalFrame(*ORIGIN_A)


@pytest.fixture(scope="module", params=BACKENDS)
def deployment(request: pytest.FixtureRequest) -> Iterator[LiveDeployment]:
    with two_facility_deployment(request.param, "bt-evacuations-", BADGETRACK_FIX_ON_DEMAND=False,
                                 BADGETRACK_MUSTER_INTERVAL_S=0.2) as deployment:
        yield deployment


def _client(deployment: LiveDeployment, token: str) -> httpx.Client:
    return httpx.Client(base_url=deployment.base_url, headers={"Authorization": f"Bearer {deployment.tokens[token]}"},
                        timeout=30)


def _heard_at(deployment: LiveDeployment, dev: str, north_m: float, east_m: float, *, ago_s: float,
              f_cnt: int) -> None:
    """One 30-s uplink of ``dev`` ending ``ago_s`` ago, standing at (north, east) with a 3 m fix."""
    lat, lon = FRAME.to_geodetic(north_m, east_m)
    end_s = time.time() - ago_s
    fix = Fix(offset_s=1.0, lat=float(lat), lon=float(lon), alt_m=10, hacc_m=3.0, course_deg=0.0, cacc_deg=10)
    uplink = Uplink(t0=int(end_s - 30), segments=(Segment(0, 30.0, 0.0, 0.0),), fix=fix)
    body = ttn_uplink_body(dev_eui=dev, f_cnt=f_cnt, payload=encode_uplink(uplink), application_id="app-a",
                           received_at=datetime.fromtimestamp(uplink.end_s + 1.0, UTC))
    with _client(deployment, "ingest_a") as client:
        assert client.post(TTN, json=body).status_code == 200


def _status_from_track(admin: httpx.Client, dev: str, started_at: datetime) -> str:
    """The status the stored track implies: its newest point's 95 % circle inside the muster
    rectangle (local metres), heard since the start."""
    badge = admin.get(f"/api/v1/badges/{dev}").json()
    if badge["last_uplink_at"] is None or datetime.fromisoformat(badge["last_uplink_at"]) < started_at:
        return "unknown"
    features = admin.get(f"/api/v1/badges/{dev}/track").json()["features"]
    lon, lat = features[-1]["geometry"]["coordinates"]
    radius_m = features[-1]["properties"]["accuracy_m"]
    north, east = FRAME.ned_of_fix(lat, lon)
    inside = (MUSTER_NORTH_M[0] + radius_m <= north <= MUSTER_NORTH_M[1] - radius_m
              and MUSTER_EAST_M[0] + radius_m <= east <= MUSTER_EAST_M[1] - radius_m)
    return "safe" if inside else "in_danger"


def _next_muster(ws: object, evacuation_id: int, want: dict[str, str], timeout_s: float = 30.0) -> dict[str, object]:
    deadline = time.monotonic() + timeout_s
    last: dict[str, object] = {}
    while time.monotonic() < deadline:
        message = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))  # type: ignore[attr-defined]
        if message["type"] != "muster" or message["id"] != evacuation_id:
            continue
        last = message
        statuses = {b["badge"]: b["status"] for b in message["badges"]}  # type: ignore[index]
        if all(statuses.get(dev) == status for dev, status in want.items()):
            return message
    raise AssertionError(f"no muster message with {want}; last {last}")


def test_the_board_follows_each_badge_to_the_muster_point_and_is_kept(deployment: LiveDeployment) -> None:
    walker, stayer, silent = _eui("a1"), _eui("a2"), _eui("a3")
    with _client(deployment, "admin_a") as admin, _client(deployment, "manager_a") as manager, \
            _client(deployment, "manager_b") as manager_b:
        geometry = local_rectangle(FRAME, MUSTER_NORTH_M, MUSTER_EAST_M)
        zone = {"name": "assembly A", "kind": "muster", "geometry": geometry}
        assert admin.post("/api/v1/geofences", json=zone).status_code == 201
        for index, dev in enumerate((walker, stayer, silent)):
            _heard_at(deployment, dev, 0.0, 10.0 * index, ago_s=120.0, f_cnt=1)

        url = f"/api/v1/facilities/{deployment.facility_a}/evacuate"
        assert manager.post(url).status_code == 403
        started = admin.post(url)
        assert started.status_code == 200, started.text
        evacuation_id = started.json()["evacuation_id"]
        assert admin.post(url).json()["evacuation_id"] == evacuation_id  # one running per facility
        assert [e["id"] for e in manager.get("/api/v1/evacuations", params={"active": True}).json()] == [evacuation_id]
        board_url = f"/api/v1/evacuations/{evacuation_id}"
        assert manager_b.get(board_url).status_code == 404  # another facility's

        board = manager.get(board_url).json()
        statuses = {b["badge"]: b["status"] for b in board["badges"]}
        assert {statuses[d] for d in (walker, stayer, silent)} == {"unknown"}  # nobody heard since the start
        started_at = datetime.fromisoformat(board["started_at"])

        token = deployment.tokens["manager_a"]
        with connect(f"{deployment.ws_url}?token={token}", open_timeout=10) as ws:
            _heard_at(deployment, walker, 230.0, 0.0, ago_s=0.0, f_cnt=2)  # at the assembly point
            _heard_at(deployment, stayer, 0.0, 10.0, ago_s=0.0, f_cnt=2)  # heard, still at work
            message = _next_muster(ws, evacuation_id, {walker: "safe", stayer: "in_danger", silent: "unknown"})
        board = manager.get(board_url).json()
        for dev in (walker, stayer, silent):
            entry = next(b for b in board["badges"] if b["badge"] == dev)
            assert entry["status"] == _status_from_track(admin, dev, started_at), entry  # API == stored tracks
            assert entry["status"] == next(b["status"] for b in message["badges"] if b["badge"] == dev)  # == stream
        walker_entry = next(b for b in board["badges"] if b["badge"] == walker)
        assert walker_entry["accuracy_m"] > 0 and walker_entry["age_s"] < 60 and walker_entry["lat"] is not None
        assert board["counts"]["safe"] >= 1 and sum(board["counts"].values()) == len(board["badges"])
        order = [b["status"] for b in board["badges"]]
        assert order == sorted(order, key=["in_danger", "unknown", "safe"].index)  # the unaccounted first
        # A muster zone raises no geofence alert: it is not a restricted or permitted area.
        assert not [a for a in admin.get("/api/v1/alerts", params={"badge": walker}).json()["items"]
                    if a["type"].startswith("geofence")]

        assert manager.post(f"{board_url}/end").status_code == 403
        ended = admin.post(f"{board_url}/end")
        assert ended.status_code == 200, ended.text
        assert ended.json()["ended_at"] is not None
        assert admin.post(f"{board_url}/end").status_code == 409
        assert manager.get("/api/v1/evacuations", params={"active": True}).json() == []
        # The record: frozen at the end, with every change, as CSV.
        _heard_at(deployment, stayer, 230.0, 5.0, ago_s=0.0, f_cnt=3)  # arrives after the end
        kept = manager.get(board_url).json()
        assert {b["badge"]: b["status"] for b in kept["badges"]}[stayer] == "in_danger"
        exported = manager.get(f"{board_url}/csv")
        assert exported.status_code == 200 and exported.headers["content-type"].startswith("text/csv")
        rows = list(csv.DictReader(io.StringIO(exported.text)))
        walker_rows = [r["status"] for r in rows if r["badge"] == walker]
        assert walker_rows[0] == "unknown" and walker_rows[-1] == "safe", rows
        assert [r["status"] for r in rows if r["badge"] == silent] == ["unknown"]
        audit = admin.get("/api/v1/audit", params={"action": "evacuation"}).json()["items"]
        reads = {next(k for k in e["detail"] if k != "evacuation") for e in audit}
        assert reads >= {"board", "end", "csv"}
        assert manager.get("/api/v1/evacuations/999999").status_code == 404


def test_a_named_alert_starts_no_evacuation_and_me_tells_the_key(deployment: LiveDeployment) -> None:
    with _client(deployment, "admin_a") as admin, _client(deployment, "manager_a") as manager:
        dev = _eui("b1")
        _heard_at(deployment, dev, 0.0, 0.0, ago_s=0.0, f_cnt=1)
        before = admin.get("/api/v1/evacuations").json()
        answer = admin.post(f"/api/v1/facilities/{deployment.facility_a}/evacuate", json={"badges": [dev]}).json()
        assert answer["evacuation_id"] is None and admin.get("/api/v1/evacuations").json() == before
        me = manager.get("/api/v1/me").json()
        assert (me["role"], me["facility_id"]) == ("manager", deployment.facility_a) and me["key_id"] > 0
        assert admin.get("/api/v1/me").json()["role"] == "admin"
