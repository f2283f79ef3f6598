"""Issue #15's goals that must hold on the simulated walks, not only in hand calculations:
the 0x01 policy never spends more than the daily downlink budget of a badge in any 24 hours over
a whole wear day, and the battery days estimated from a policy's rates (what the badge API states)
are within 10 % of the energy model integrated event by event over the simulated shift."""

from __future__ import annotations

from bench.gnss_pareto import Policy, evaluate
from fusion.downlink_budget import BudgetSettings

REFERENCE_TARGET_M = 10.0
SF = 7


def test_the_interval_policy_stays_within_the_daily_budget_over_a_wear_day() -> None:
    # The tightest target spends the most: over 8 hours it would want far more than 10 changes.
    policies = (Policy("0x01", 6.0), Policy("0x02", 6.0))
    interval, per_fix = evaluate(("mostly still 8h", "nominal", 0, policies, REFERENCE_TARGET_M, SF))
    assert 0 < interval.max_downlinks_24h <= BudgetSettings().per_day, interval.max_downlinks_24h
    # The 0x02 rule on the same day is far over it: the budget, not the walk, is what holds 0x01.
    assert per_fix.max_downlinks_24h > 3 * BudgetSettings().per_day, per_fix.max_downlinks_24h


def test_battery_days_estimate_is_within_10_percent_of_the_integral_over_the_shift() -> None:
    policies = (Policy("fixed", 60.0), Policy("fixed", 900.0), Policy("0x01", 10.0), Policy("0x02", 10.0),
                Policy("stop", 60.0))
    for scenario in ("shift", "mostly still"):
        for policy, row in zip(policies, evaluate((scenario, "nominal", 1, policies, REFERENCE_TARGET_M, SF))):
            assert row.fixes > 0 and row.days_integrated > 0.0, (scenario, policy)
            assert abs(row.days_estimated / row.days_integrated - 1.0) <= 0.10, (scenario, policy, row.days_estimated,
                                                                                 row.days_integrated)
