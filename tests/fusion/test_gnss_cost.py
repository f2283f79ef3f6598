"""Battery days per accuracy target from the measured front and the energy model."""

from __future__ import annotations

import pytest

from fusion.energy import BadgeEnergyModel
from fusion.gnss_cost import MEASURED_FRONT, target_costs


def test_days_by_hand_for_one_target() -> None:
    model = BadgeEnergyModel()
    cost = next(c for c in target_costs(model, 120.0, 7) if c.wearer == "walking" and c.target_m == 10.0)
    point = next(p for p in MEASURED_FRONT["walking"] if p.target_m == 10.0)
    # 120 uplinks of 20 bytes and 48.8 of 30 bytes: mean 22.9 -> 23 bytes, 36 PHY bytes at SF7:
    # 8*36 - 28 + 44 = 304 -> ceil(304/28) = 11 -> 55 + 8 = 63 symbols + 12.25 preamble = 75.25
    # symbols of 1.024 ms; charge 0.077056 s * 29 mA + 12 * 1.024 ms * 11.5 mA.
    per_uplink = 75.25 * 1.024e-3 * 29.0 + 12 * 1.024e-3 * 11.5
    per_hour = point.fixes_per_h * 42.0 + (120.0 + point.fixes_per_h) * per_uplink
    expected = 800.0 / (0.595 + per_hour / 3600.0) / 24.0
    assert cost.battery_days == pytest.approx(expected, rel=1e-9)


def test_battery_days_scale_with_the_capacity() -> None:
    small = target_costs(BadgeEnergyModel(battery_mah=500.0), 120.0, 7)
    large = target_costs(BadgeEnergyModel(battery_mah=2000.0), 120.0, 7)
    assert all(b.battery_days == pytest.approx(4.0 * a.battery_days) for a, b in zip(small, large))
