"""The badge's ``filter`` block: an accepted fix the filter withdraws later counts in
``fixes_withdrawn``, apart from ``outliers_rejected``, through ingest, the stored checkpoint and a
reprocess (docs/api.md "Badges", docs/fusion.md "Withdrawing an accepted fix")."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select

from app.db.models import Badge
from app.pipeline.reprocess import reprocess
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from ingest.codec import encode_uplink
from ingest.messages import NetworkUplink
from tests.api.conftest import Deployment
from tests.fusion._ekf_helpers import patrol_with_multipath

ORIGIN = (-25.4284, -49.2733)
DEV_EUI = "f0000000000000f9"


def _health(api: Deployment) -> dict[str, Any]:
    with api.client("operator") as client:
        response = client.get(f"/api/v1/badges/{DEV_EUI}")
        assert response.status_code == 200, response.text
        health = response.json()["filter"]
    assert health is not None
    return health


def _state(api: Deployment) -> bytes:
    with api.app.state.session_factory() as session:
        state = session.scalars(select(Badge.filter_state).where(Badge.dev_eui == DEV_EUI)).one()
    assert state is not None
    return bytes(state)


def test_a_withdrawn_fix_shows_in_the_filter_block_and_survives_the_checkpoint(api: Deployment) -> None:
    with api.client("operator") as operator:
        created = operator.post("/api/v1/facilities", json={
            "name": "withdrawn-fix", "origin": {"lat": ORIGIN[0], "lon": ORIGIN[1]}, "applications": ["app-withdraw"]})
        assert created.status_code == 201, created.text
    start_s = int(datetime.now(UTC).timestamp()) - 2 * 3600
    # 35 m of multipath at the second sparse fix, accepted after 240 s of dead reckoning and
    # withdrawn at the second good fix after it (tests/fusion/test_ekf.py)
    uplinks, _, _, _ = patrol_with_multipath(LocalFrame(*ORIGIN), start_s)
    for f_cnt, uplink in enumerate(uplinks):
        end_s = uplink.t0 + sum(seg.duration_s for seg in uplink.segments)
        outcome = api.app.state.pipeline.ingest(NetworkUplink(
            network="ttn", dev_eui=DEV_EUI, application_id="app-withdraw", f_cnt=f_cnt, f_port=1,
            payload=encode_uplink(uplink), received_at=datetime.fromtimestamp(end_s + 1.5, UTC),
            raw={"f_cnt": f_cnt}))
        assert outcome.status == "processed", (outcome.status, outcome.error)
    fixes = sum(u.fix is not None for u in uplinks)
    health = _health(api)
    assert health["fixes_withdrawn"] == 1 and health["outliers_rejected"] == 0
    assert health["fixes_used"] == fixes - 1
    # the stored checkpoint carries the count (since version 8; written as 9)
    state = _state(api)
    assert state[0] == 9 and BadgeFilter.from_bytes(state).summary()["fixes_withdrawn"] == 1

    # a reprocess from scratch counts again from 0 (not 2), like every counter
    factory = api.app.state.session_factory
    reprocess(factory, badge=DEV_EUI)
    assert _health(api)["fixes_withdrawn"] == 1 and _state(api) == state
    # without the withdrawal: none withdrawn, the good fixes after the multipath rejected
    reprocess(factory, badge=DEV_EUI, config=FilterConfig(withdraw_min_gap_s=0.0))
    off = _health(api)
    assert off["fixes_withdrawn"] == 0 and off["outliers_rejected"] >= 2
    reprocess(factory, badge=DEV_EUI)
    assert _state(api) == state
