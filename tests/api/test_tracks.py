"""Track exports over HTTP: GeoJSON shape, GPX 1.1 structure, CSV, and streaming of a long track.

Each format is compared point by point with what ``app.tracks.reads.read_track`` reads from the
database for the same badge and range, so the exports are checked against the stored track and
not against themselves.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import xml.etree.ElementTree as ET
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import xmlschema
from sqlalchemy import select

from app.db.models import Badge
from app.tracks.export import GPX_EXTENSION_NS
from app.tracks.reads import read_track
from fusion.geodesy import LocalFrame
from tests.api.conftest import ORIGIN_A, Deployment, simulated_messages

GPX_NS = "http://www.topografix.com/GPX/1/1"
GPX_XSD = str(Path(__file__).parent / "data" / "gpx-1.1.xsd")
RFC3339_UTC = re.compile(r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d+)?Z$")

# GPX 1.1 XSD (gpx.xsd) sequences of the elements we emit, in schema order. An element may be
# absent (all are minOccurs=0 here) but never out of this order.
GPX_SEQUENCE = ["metadata", "wpt", "rte", "trk", "extensions"]
METADATA_SEQUENCE = ["name", "desc", "author", "copyright", "link", "time", "keywords", "bounds", "extensions"]
TRK_SEQUENCE = ["name", "cmt", "desc", "src", "link", "number", "type", "extensions", "trkseg"]
WPT_SEQUENCE = [
    "ele", "time", "magvar", "geoidheight", "name", "cmt", "desc", "src", "link", "sym", "type", "fix", "sat",
    "hdop", "vdop", "pdop", "ageofdgpsdata", "dgpsid", "extensions",
]
REPEATABLE = {"wpt", "rte", "trk", "link", "trkseg", "trkpt"}


def parse_time(text: str) -> float:
    assert RFC3339_UTC.match(text), text
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def angle_diff_deg(a: Any, b: Any) -> Any:
    """a - b wrapped to [-180, 180): 0.00 and 359.997 are 0.003 apart."""
    return (np.asarray(a, dtype=float) - np.asarray(b, dtype=float) + 180.0) % 360.0 - 180.0


def local(tag: str, namespace: str = GPX_NS) -> str:
    prefix = "{" + namespace + "}"
    assert tag.startswith(prefix), f"{tag} outside {namespace}"
    return tag[len(prefix):]


def assert_in_schema_order(element: ET.Element, sequence: list[str]) -> None:
    names = [local(child.tag) for child in element]
    positions = [sequence.index(name) for name in names]  # ValueError = element the schema does not allow
    assert positions == sorted(positions), f"{element.tag}: {names} out of schema order"
    for name in set(names) - REPEATABLE:
        assert names.count(name) == 1, f"{element.tag}: {name} repeated"


def stored_track(api: Deployment, dev_eui: str, start: datetime, end: datetime) -> Any:
    with api.app.state.session_factory() as session:
        badge_id = session.scalars(select(Badge.id).where(Badge.dev_eui == dev_eui)).one()
        return read_track(session, badge_id, start, end)


def window(api: Deployment) -> tuple[datetime, datetime]:
    start = datetime.fromtimestamp(api.walk_start_s - 60, UTC)
    return start, start + timedelta(hours=2)


def params(start: datetime, end: datetime, **extra: str) -> dict[str, str]:
    return {"start": start.isoformat(), "end": end.isoformat(), **extra}


def test_geojson_matches_the_stored_track(api: Deployment) -> None:
    dev_eui = api.badges["a"][0]
    start, end = window(api)
    with api.client("manager_a") as client:
        response = client.get(f"/api/v1/badges/{dev_eui}/track", params=params(start, end))
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("application/geo+json")
    document = response.json()
    assert document["type"] == "FeatureCollection" and document["badge"] == dev_eui
    assert document["smoothed"] is False
    assert parse_time(document["start"]) == pytest.approx(start.timestamp())
    stored = stored_track(api, dev_eui, start, end)
    features = document["features"]
    assert len(features) == len(stored) > 100
    lon = np.array([f["geometry"]["coordinates"][0] for f in features])
    lat = np.array([f["geometry"]["coordinates"][1] for f in features])
    times = np.array([parse_time(f["properties"]["time"]) for f in features])
    accuracy = np.array([f["properties"]["accuracy_m"] for f in features])
    heading = np.array([f["properties"]["heading_deg"] for f in features])
    assert {f["type"] for f in features} == {"Feature"} and {f["geometry"]["type"] for f in features} == {"Point"}
    np.testing.assert_allclose(lon, stored.lon_deg, atol=1e-7)  # [lon, lat] order, 7 decimals
    np.testing.assert_allclose(lat, stored.lat_deg, atol=1e-7)
    np.testing.assert_allclose(times, stored.time_s, atol=1e-3)
    np.testing.assert_allclose(accuracy, stored.accuracy_m, atol=0.006)
    assert np.all(np.abs(angle_diff_deg(heading, stored.heading_deg)) < 0.006)
    assert np.all(np.diff(times) >= 0) and start.timestamp() <= times[0] and times[-1] < end.timestamp()
    # Near the facility origin (the walks are ~300 m wide), accuracy positive, heading in [0, 360).
    assert np.all(np.abs(lat - ORIGIN_A[0]) < 0.02) and np.all(np.abs(lon - ORIGIN_A[1]) < 0.02)
    assert np.all(accuracy > 0) and np.all((heading >= 0) & (heading < 360))


def test_range_selects_points_inside_it(api: Deployment) -> None:
    dev_eui = api.badges["a"][1]
    start = datetime.fromtimestamp(api.walk_start_s + 300, UTC)
    end = start + timedelta(minutes=5)
    with api.client("admin_a") as client:
        features = client.get(f"/api/v1/badges/{dev_eui}/track", params=params(start, end)).json()["features"]
    times = [parse_time(f["properties"]["time"]) for f in features]
    assert times and min(times) >= start.timestamp() and max(times) < end.timestamp()
    assert len(features) == len(stored_track(api, dev_eui, start, end))


def test_gpx_is_gpx_1_1_in_schema_order(api: Deployment) -> None:
    dev_eui = api.badges["b"][0]
    start, end = window(api)
    with api.client("manager_b") as client:
        response = client.get(f"/api/v1/badges/{dev_eui}/track", params=params(start, end, format="gpx"))
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("application/gpx+xml")
    assert response.headers["content-disposition"].startswith("attachment;")
    assert response.text.startswith('<?xml version="1.0" encoding="UTF-8"?>')
    root = ET.fromstring(response.content)
    assert local(root.tag) == "gpx" and root.get("version") == "1.1" and root.get("creator")
    assert_in_schema_order(root, GPX_SEQUENCE)
    metadata = root.find(f"{{{GPX_NS}}}metadata")
    assert metadata is not None
    assert_in_schema_order(metadata, METADATA_SEQUENCE)
    parse_time(metadata.findtext(f"{{{GPX_NS}}}time") or "")
    tracks = root.findall(f"{{{GPX_NS}}}trk")
    assert len(tracks) == 1
    assert_in_schema_order(tracks[0], TRK_SEQUENCE)
    segments = tracks[0].findall(f"{{{GPX_NS}}}trkseg")
    assert segments
    points = [point for segment in segments for point in segment]
    for segment in segments:
        assert {local(child.tag) for child in segment} <= {"trkpt"}
    stored = stored_track(api, dev_eui, start, end)
    assert len(points) == len(stored) > 100
    for point, lat, lon, time_s, accuracy, heading in zip(
        points, stored.lat_deg, stored.lon_deg, stored.time_s, stored.accuracy_m, stored.heading_deg, strict=True
    ):
        assert set(point.attrib) == {"lat", "lon"}
        assert -90 <= float(point.get("lat", "nan")) <= 90 and -180 <= float(point.get("lon", "nan")) <= 180
        assert float(point.get("lat", "nan")) == pytest.approx(lat, abs=1e-7)
        assert float(point.get("lon", "nan")) == pytest.approx(lon, abs=1e-7)
        assert_in_schema_order(point, WPT_SEQUENCE)
        assert parse_time(point.findtext(f"{{{GPX_NS}}}time") or "") == pytest.approx(time_s, abs=1e-3)
        extensions = point.find(f"{{{GPX_NS}}}extensions")
        assert extensions is not None
        # xsd:any namespace="##other": extension elements must not be in the GPX namespace.
        values = {local(child.tag, GPX_EXTENSION_NS): float(child.text or "nan") for child in extensions}
        assert values["accuracy_m"] == pytest.approx(accuracy, abs=0.006)
        assert abs(angle_diff_deg(values["heading_deg"], heading)) < 0.006
        assert 0 <= values["heading_deg"] < 360


def test_gpx_is_valid_against_the_gpx_1_1_xsd(api: Deployment) -> None:
    """The official schema (tests/api/data/gpx-1.1.xsd), on a seeded track and on an empty one."""
    dev_eui = api.badges["a"][1]
    start, end = window(api)
    with api.client("operator") as client:
        response = client.get(f"/api/v1/badges/{dev_eui}/track", params=params(start, end, format="gpx"))
        empty = client.get(f"/api/v1/badges/{dev_eui}/track", params=params(start - timedelta(days=2),
                                                                           start - timedelta(days=1), format="gpx"))
    schema = xmlschema.XMLSchema(GPX_XSD)
    errors = [str(error)[:300] for error in schema.iter_errors(response.text)]
    assert errors == []
    assert schema.is_valid(empty.text)
    # The validator is not vacuous: a misplaced element is an error.
    broken = response.text.replace("<trk><name>", "<trk><number>x</number><name>", 1)
    assert not schema.is_valid(broken)


def test_gpx_segments_split_at_long_silences() -> None:
    from app.tracks.chunks import TrackArrays
    from app.tracks.export import GPX_SEGMENT_GAP_S, gpx_stream

    time_s = np.array([0.0, 1.0, 2.0, 2.0 + GPX_SEGMENT_GAP_S + 1.0, 4.0 + GPX_SEGMENT_GAP_S])
    chunk = TrackArrays(time_s + 1.7e9, np.full(5, -23.5), np.full(5, -46.6), np.full(5, 10.0, np.float32),
                        np.full(5, 3.0, np.float32))
    second = TrackArrays(np.array([1.7e9 + 10_000.0]), np.array([-23.5]), np.array([-46.6]),
                         np.array([359.999], np.float32), np.array([2.0], np.float32))
    text = b"".join(gpx_stream([chunk, second], name="n", description="d", created="2026-01-01T00:00:00Z"))
    root = ET.fromstring(text)
    segments = root.findall(f"{{{GPX_NS}}}trk/{{{GPX_NS}}}trkseg")
    assert [len(segment) for segment in segments] == [3, 2, 1]
    assert xmlschema.XMLSchema(GPX_XSD).is_valid(text.decode())
    assert "<bt:heading_deg>0.00</bt:heading_deg>" in text.decode()


def test_csv_parses_with_header_and_same_points(api: Deployment) -> None:
    dev_eui = api.badges["a"][0]
    start, end = window(api)
    with api.client("operator") as client:
        response = client.get(f"/api/v1/badges/{dev_eui}/track", params=params(start, end, format="csv"))
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(response.text)))
    assert rows[0] == ["time", "lat", "lon", "accuracy_m", "heading_deg"]
    stored = stored_track(api, dev_eui, start, end)
    assert len(rows) - 1 == len(stored)
    data = np.array([[parse_time(r[0]), *map(float, r[1:])] for r in rows[1:]])
    np.testing.assert_allclose(data[:, 0], stored.time_s, atol=1e-3)
    np.testing.assert_allclose(data[:, 1], stored.lat_deg, atol=1e-7)
    np.testing.assert_allclose(data[:, 2], stored.lon_deg, atol=1e-7)


def test_empty_range_gives_valid_empty_documents(api: Deployment) -> None:
    dev_eui = api.badges["a"][0]
    end = datetime.fromtimestamp(api.walk_start_s - 3600, UTC)
    start = end - timedelta(hours=1)
    with api.client("manager_a") as client:
        url = f"/api/v1/badges/{dev_eui}/track"
        assert client.get(url, params=params(start, end)).json()["features"] == []
        gpx = ET.fromstring(client.get(url, params=params(start, end, format="gpx")).content)
        assert gpx.find(f"{{{GPX_NS}}}trk") is not None
        assert client.get(url, params=params(start, end, format="csv")).text == "time,lat,lon,accuracy_m,heading_deg\n"


def test_smoothed_track_has_the_real_time_timestamps(api: Deployment) -> None:
    dev_eui = api.badges["a"][0]
    start, end = window(api)
    with api.client("manager_a") as client:
        url = f"/api/v1/badges/{dev_eui}/track"
        realtime = client.get(url, params=params(start, end)).json()
        smoothed = client.get(url, params=params(start, end, smooth="true")).json()
    assert smoothed["smoothed"] is True
    t_rt = [f["properties"]["time"] for f in realtime["features"]]
    t_sm = [f["properties"]["time"] for f in smoothed["features"]]
    assert t_sm and set(t_sm) <= set(t_rt)
    rt = {f["properties"]["time"]: f["geometry"]["coordinates"] for f in realtime["features"]}
    shifts = [math.dist(rt[f["properties"]["time"]], f["geometry"]["coordinates"]) for f in smoothed["features"]]
    assert max(shifts) > 0  # smoothing moved something, and not far (1e-3 degree ~ 100 m)
    assert max(shifts) < 1e-3


LONG_BADGE = "a00000000000000f"
LONG_WALK_S = 4 * 3600.0


@pytest.fixture(scope="module")
def long_track(api: Deployment) -> tuple[str, datetime, datetime]:
    """A 4-hour walk of its own badge (tens of thousands of points, several megabytes of GeoJSON)."""
    start_s = int(datetime.now(UTC).timestamp() - LONG_WALK_S - 3600)
    with api.app.state.session_factory() as session:
        seeded = session.scalars(select(Badge.id).where(Badge.dev_eui == LONG_BADGE)).first() is not None
    if not seeded:
        messages = simulated_messages(
            LONG_BADGE, "app-a", ORIGIN_A, seed=5, start_time_s=start_s, duration_s=LONG_WALK_S
        )
        for message in messages:
            assert api.app.state.pipeline.ingest(message).status == "processed"
    start = datetime.fromtimestamp(start_s - 60, UTC)
    return LONG_BADGE, start, start + timedelta(hours=6)


def test_long_track_streams_in_pieces_and_is_complete(
    api: Deployment, long_track: tuple[str, datetime, datetime]
) -> None:
    dev_eui, start, end = long_track
    stored = stored_track(api, dev_eui, start, end)
    assert len(stored) > 5000
    pieces = 0
    body = bytearray()
    with httpx.Client(base_url=api.base_url, headers={"Authorization": f"Bearer {api.tokens['manager_a']}"}) as client:
        with client.stream("GET", f"/api/v1/badges/{dev_eui}/track", params=params(start, end)) as response:
            assert response.status_code == 200
            assert response.headers.get("transfer-encoding") == "chunked"  # no Content-Length: streamed
            for piece in response.iter_raw():
                pieces += 1
                body.extend(piece)
    assert pieces > 2
    document = json.loads(body)
    assert len(document["features"]) == len(stored)
    last = document["features"][-1]
    assert parse_time(last["properties"]["time"]) == pytest.approx(stored.time_s[-1], abs=1e-3)


def _seeded_walk(api: Deployment, seed: int) -> Any:
    """The simulated walk the fixture posted for badge ``a<seed>`` (same scenario, seed and start)."""
    from fusion.simulator import fleet_scenario, simulate
    from tests.api.conftest import WALK_S

    frame = LocalFrame(*ORIGIN_A)
    return simulate(fleet_scenario(seed, WALK_S), seed, start_time_s=api.walk_start_s, frame=frame)


def test_smoothed_track_reports_the_distance_walked_in_hindsight(api: Deployment) -> None:
    dev_eui = api.badges["a"][0]  # seeded with seed 1
    walk = _seeded_walk(api, 1)
    start, end = window(api)
    with api.client("manager_a") as client:
        url = f"/api/v1/badges/{dev_eui}/track"
        smoothed = client.get(url, params=params(start, end, smooth="true"))
        realtime = client.get(url, params=params(start, end)).json()
        mid = datetime.fromtimestamp(api.walk_start_s + 450, UTC)
        first = client.get(url, params=params(start, mid, smooth="true")).json()
        second = client.get(url, params=params(mid, end, smooth="true")).json()
        before = client.get(url, params=params(start - timedelta(hours=2), start, smooth="true")).json()
        gpx = client.get(url, params=params(start, end, smooth="true", format="gpx"))
        rows = client.get(url, params=params(start, end, smooth="true", format="csv"))
    assert smoothed.status_code == 200
    document = smoothed.json()
    assert document["type"] == "FeatureCollection" and document["smoothed"] is True
    assert document["walked_basis"] == "smoothed_step_constant"
    steps = sum(seg.steps for uplink in walk.uplinks for seg in uplink.segments)
    assert document["walked_steps"] == steps  # the whole walk is inside the window
    true_m = walk.truth.walked_distance_m(start.timestamp(), end.timestamp())
    assert true_m > 500.0
    assert abs(document["walked_m"] - true_m) < 0.05 * true_m
    assert 0.0 < document["walked_sigma_m"] < 0.05 * true_m
    # the real-time track does not claim a distance (it would need the hindsight replay)
    assert "walked_m" not in realtime
    # two halves (the second replayed from a checkpoint) add up to the whole, within its sigma
    assert first["walked_steps"] + second["walked_steps"] == steps
    halves_m = first["walked_m"] + second["walked_m"]
    assert abs(halves_m - document["walked_m"]) < 0.02 * true_m
    # before the walk: no steps, no fix, no distance
    assert before["features"] == [] and before["walked_m"] is None and before["walked_steps"] == 0
    # GPX and CSV of the smoothed track stay what they were: valid GPX 1.1, the same points
    assert gpx.status_code == 200 and xmlschema.XMLSchema(GPX_XSD).is_valid(gpx.text)
    table = list(csv.reader(io.StringIO(rows.text)))
    assert table[0] == ["time", "lat", "lon", "accuracy_m", "heading_deg"]
    assert len(table) - 1 == len(document["features"])
