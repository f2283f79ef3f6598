"""``GET /badges/{dev_eui}/energy`` and the facility's battery capacity, over the real server."""

from __future__ import annotations

from datetime import datetime

import pytest

from fusion.energy import BadgeEnergyModel, UplinkEvent, integrated_days, usage_of
from tests.api.conftest import ORIGIN_B, Deployment, simulated_messages


def _expected(api: Deployment, battery_mah: float) -> tuple[int, int, float]:
    """Uplinks, fixes and battery days of badge b2's seeded walk, from the messages themselves."""
    messages = simulated_messages(api.badges["b"][1], "app-b", ORIGIN_B, seed=12, start_time_s=int(api.walk_start_s))
    fix_times_s = [m.received_at.timestamp() for m in messages if m.payload[0] & 0x01]
    span_s = (messages[-1].received_at - messages[0].received_at).total_seconds()
    usage = usage_of(span_s, fix_times_s, [UplinkEvent(len(m.payload), 7) for m in messages])
    return len(messages), len(fix_times_s), integrated_days(BadgeEnergyModel(battery_mah=battery_mah), usage)


def test_badge_energy_from_its_archive(api: Deployment) -> None:
    dev_eui = api.badges["b"][1]
    uplinks, fixes, days = _expected(api, 1000.0)
    with api.client("manager_b") as manager:
        energy = manager.get(f"/api/v1/badges/{dev_eui}/energy").json()
    assert energy["uplinks"] == uplinks and energy["fixes"] == fixes
    assert energy["battery_capacity_mah"] == 1000.0
    assert energy["battery_days"] == pytest.approx(days, rel=1e-9)
    span_s = (datetime.fromisoformat(energy["last_uplink_at"]) - datetime.fromisoformat(energy["first_uplink_at"]))
    assert energy["fixes_per_h"] == pytest.approx(fixes * 3600.0 / span_s.total_seconds(), rel=1e-6)
    assert energy["uplinks_per_h"] == pytest.approx(uplinks * 3600.0 / span_s.total_seconds(), rel=1e-6)
    assert 0.0 < energy["airtime_s_per_h"] < 3600.0


def test_battery_capacity_is_a_facility_setting(api: Deployment) -> None:
    dev_eui = api.badges["b"][1]
    with api.client("operator") as operator, api.client("admin_b") as admin:
        assert operator.get(f"/api/v1/facilities/{api.facility_b}").json()["battery_capacity_mah"] == 1000.0
        for bad in (0, -5, 200_000, "big", None):
            refused = operator.put(f"/api/v1/facilities/{api.facility_b}", json={"battery_capacity_mah": bad})
            assert refused.status_code == 422, (bad, refused.text)
        try:
            changed = operator.put(f"/api/v1/facilities/{api.facility_b}", json={"battery_capacity_mah": 2500.0})
            assert changed.status_code == 200 and changed.json()["battery_capacity_mah"] == 2500.0
            energy = admin.get(f"/api/v1/badges/{dev_eui}/energy").json()
            assert energy["battery_capacity_mah"] == 2500.0
            assert energy["battery_days"] == pytest.approx(_expected(api, 2500.0)[2], rel=1e-9)
        finally:
            operator.put(f"/api/v1/facilities/{api.facility_b}", json={"battery_capacity_mah": 1000.0})
        created = operator.post("/api/v1/facilities", json={"name": "energy-cells", "battery_capacity_mah": 600})
        assert created.status_code == 201 and created.json()["battery_capacity_mah"] == 600.0
        assert operator.delete(f"/api/v1/facilities/{created.json()['id']}").status_code == 204


def test_badge_energy_window_and_access(api: Deployment) -> None:
    dev_eui = api.badges["b"][1]
    with api.client("manager_b") as manager:
        empty = manager.get(f"/api/v1/badges/{dev_eui}/energy", params={"hours": 1}).json()
        assert empty["uplinks"] == 0 and empty["battery_days"] is None and empty["fixes_per_h"] is None
        for bad in (0, 721, "day"):
            assert manager.get(f"/api/v1/badges/{dev_eui}/energy", params={"hours": bad}).status_code == 422
        assert manager.get("/api/v1/badges/ffffffffffffffff/energy").status_code == 404
    with api.client("manager_a") as other:
        assert other.get(f"/api/v1/badges/{dev_eui}/energy").status_code == 404


def test_facility_gnss_cost_per_target(api: Deployment) -> None:
    with api.client("manager_b") as manager:
        response = manager.get(f"/api/v1/facilities/{api.facility_b}/gnss-cost")
        assert response.status_code == 200, response.text
        cost = response.json()
        assert cost["battery_capacity_mah"] == 1000.0 and cost["accuracy_target_m"] == 10.0
        assert cost["front_seeds"] >= 10 and cost["sensor_profile"] == "nominal"
        for wearer in ("walking", "mostly still"):
            rows = sorted((r for r in cost["targets"] if r["wearer"] == wearer), key=lambda r: r["target_m"])
            assert len(rows) >= 4
            # A looser target never costs more fixes, so never fewer battery days.
            assert all(a["fixes_per_h"] >= b["fixes_per_h"] and a["battery_days"] <= b["battery_days"]
                       for a, b in zip(rows, rows[1:]))
        # The same fixes at SF12 cost the radio far more than at SF7.
        slow = manager.get(f"/api/v1/facilities/{api.facility_b}/gnss-cost", params={"spreading_factor": 12}).json()
        assert all(s["battery_days"] < 0.8 * f["battery_days"] for s, f in zip(slow["targets"], cost["targets"]))
        for bad in ({"spreading_factor": 6}, {"uplinks_per_h": 0}, {"uplinks_per_h": "often"}):
            assert manager.get(f"/api/v1/facilities/{api.facility_b}/gnss-cost", params=bad).status_code == 422
    with api.client("manager_a") as other:
        assert other.get(f"/api/v1/facilities/{api.facility_b}/gnss-cost").status_code == 404
