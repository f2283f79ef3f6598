"""``/healthz``, ``/readyz`` and ``/metrics`` of a live server on each database."""

from __future__ import annotations

import json
import re
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest
from sqlalchemy import text

from app.api.app import create_app
from app.db.migrate import head_revision, upgrade
from fusion.uplink import Fix, Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body
from tests.conftest import backend_database
from tests.e2e.conftest import ORIGIN, Server, make_settings
from tests.live_server import live_server

DEV_EUI = "70b3d57ed0001234"


def sample(text: str, name: str, **labels: str) -> float:
    """The value of one sample of a Prometheus text exposition (0 when absent)."""
    wanted = ",".join(f'{key}="{value}"' for key, value in labels.items())
    pattern = re.escape(name) + (r"\{" + re.escape(wanted) + r"\}" if labels else "") + r" (\S+)$"
    values = [float(match) for match in re.findall(pattern, text, flags=re.MULTILINE)]
    return sum(values)


def uplink_body(f_cnt: int, t0: int, *, fix: bool = False) -> dict[str, object]:
    gnss = Fix(offset_s=20.0, lat=ORIGIN[0] + 1e-4, lon=ORIGIN[1], alt_m=5, hacc_m=3.0, course_deg=None,
               cacc_deg=None) if fix else None
    uplink = Uplink(t0=t0, segments=(Segment(10, 30.0, 7.0, 2.0),), fix=gnss)
    return ttn_uplink_body(dev_eui=DEV_EUI, f_cnt=f_cnt, payload=encode_uplink(uplink), received_at=datetime.now(UTC))


def test_healthz_and_readyz_answer_without_a_token(server: Server) -> None:
    with httpx.Client(base_url=server.base_url, timeout=10) as client:
        assert client.get("/healthz").json() == {"status": "ok"}
        ready = client.get("/readyz")
        assert ready.status_code == 200, ready.text
        assert ready.json() == {"status": "ready"}
        assert "/readyz" not in client.get("/openapi.json").json()["paths"]  # not part of the API


def test_readyz_reports_a_dead_background_job(server: Server) -> None:
    server.app.state.webhook_worker.stop()
    ready = httpx.get(f"{server.base_url}/readyz", timeout=10)
    assert ready.status_code == 503
    assert ready.json()["problems"] == ["background job webhooks not running"]
    assert ready.headers["retry-after"]


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_readyz_refuses_a_schema_behind_the_head_revision(backend: str, tmp_path: Path) -> None:
    """As after a restore of an older backup under a running server (its startup needs the head)."""
    with backend_database(backend, tmp_path) as url:
        upgrade(url)
        app = create_app(make_settings(url))
        with live_server(app) as base_url:
            assert httpx.get(f"{base_url}/readyz", timeout=10).status_code == 200
            with app.state.engine.begin() as connection:
                connection.execute(text("UPDATE alembic_version SET version_num = '0004'"))
            ready = httpx.get(f"{base_url}/readyz", timeout=10)
            assert ready.status_code == 503
            assert ready.json()["problems"] == [f"schema at revision 0004, expected {head_revision()} "
                                                "(run badgetrack migrate)"]
            assert httpx.get(f"{base_url}/healthz", timeout=10).status_code == 200
        app.state.engine.dispose()


def test_metrics_count_what_the_pipeline_committed(server: Server) -> None:
    before = httpx.get(f"{server.base_url}/metrics", timeout=10).text
    t0 = int(time.time()) - 3600
    with server.ingest() as client:
        for f_cnt in range(3):
            response = client.post("/api/v1/ingest/ttn", json=uplink_body(f_cnt, t0 + 30 * f_cnt, fix=True))
            assert response.status_code == 200, response.text
        assert client.post("/api/v1/ingest/ttn", json=uplink_body(2, t0 + 60, fix=True)).json()["status"] == "duplicate"
    response = httpx.get(f"{server.base_url}/metrics", timeout=10)
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain; version=")
    after = response.text

    def delta(name: str, **labels: str) -> float:
        return sample(after, name, **labels) - sample(before, name, **labels)

    assert delta("badgetrack_uplinks_total", network="ttn", outcome="processed") == 3
    assert delta("badgetrack_uplinks_total", network="ttn", outcome="duplicate") == 1
    assert delta("badgetrack_ingest_duration_seconds_count") == 4
    assert delta("badgetrack_ingest_batch_points_count") == 3
    assert delta("badgetrack_fixes_total", result="used") + delta("badgetrack_fixes_total", result="rejected") == 3
    for name in ("badgetrack_alerts_total", "badgetrack_webhook_deliveries_total", "badgetrack_downlinks_total",
                 "badgetrack_subscription_backlog", "badgetrack_live_badges", "badgetrack_websocket_clients",
                 "badgetrack_live_messages_dropped_total",
                 "badgetrack_filter_reinitialisations_total"):
        assert f"# TYPE {name.removesuffix('_total')}" in after, name


def test_metrics_need_the_token_when_one_is_configured(tmp_path: Path) -> None:
    settings = make_settings(f"sqlite:///{tmp_path / 'm.db'}", BADGETRACK_METRICS_TOKEN="scrape-secret")
    upgrade(settings.database_url)
    app = create_app(settings)
    with live_server(app) as base_url:
        assert httpx.get(f"{base_url}/metrics", timeout=10).status_code == 401
        wrong = httpx.get(f"{base_url}/metrics", headers={"Authorization": "Bearer nope"}, timeout=10)
        assert wrong.status_code == 401 and wrong.headers["www-authenticate"] == "Bearer"
        right = httpx.get(f"{base_url}/metrics", headers={"Authorization": "Bearer scrape-secret"}, timeout=10)
        assert right.status_code == 200 and "badgetrack_uplinks_total" in right.text
        assert httpx.get(f"{base_url}/healthz", timeout=10).status_code == 200  # health stays open
    app.state.engine.dispose()


def test_the_sample_dashboard_queries_only_metrics_the_server_exposes(server: Server) -> None:
    dashboard = json.loads((Path(__file__).resolve().parents[2] / "docs" / "grafana-dashboard.json").read_text())
    queried = {name for panel in dashboard["panels"] for target in panel["targets"]
               for name in re.findall(r"badgetrack_\w+", target["expr"])}
    exposed = httpx.get(f"{server.base_url}/metrics", timeout=10).text

    def family(name: str) -> str:
        return re.sub(r"_(bucket|count|sum|total)$", "", name)

    families = {family(name) for name in re.findall(r"^# TYPE (\w+) ", exposed, flags=re.MULTILINE)}
    assert queried and {family(name) for name in queried} <= families
