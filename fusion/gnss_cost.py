"""What a facility's accuracy target costs: GNSS fixes per hour and battery days.

The fixes/h and p95 per target are the predicted-interval policy's (``fusion.gnss_policy``) as
``bench/gnss_pareto.py`` measured them on the simulator's walks (20 seeds, bench/RESULTS.md,
2026-12-18): a wearer who walks most of the time (the 60-minute shift, standing 17 %) and one
who mostly stands (standing 69 %). Re-run the benchmark and update ``MEASURED_FRONT`` when the
filter or the policy changes. Battery days follow from ``fusion.energy`` for the facility's
battery and the badge's uplink schedule: the scheduled uplinks plus one short uplink per fix
(the badge sends each fix at once).
"""

from __future__ import annotations

from dataclasses import dataclass

from fusion.energy import BadgeEnergyModel, Rates, estimated_days

# Protocol v1 payloads: a 30-s uplink with two segments (6 + 2 * 7 bytes); a fix uplink with one
# segment and the fix (6 + 7 + 17).
SCHEDULED_PAYLOAD_BYTES = 20
FIX_PAYLOAD_BYTES = 30


@dataclass(frozen=True, slots=True)
class FrontPoint:
    target_m: float
    fixes_per_h: float
    p95_m: float  # real-time, over all points of 20 simulated walks


MEASURED_FRONT: dict[str, tuple[FrontPoint, ...]] = {
    "walking": (
        FrontPoint(6.0, 59.9, 8.7), FrontPoint(8.0, 59.9, 8.7), FrontPoint(10.0, 48.8, 9.4),
        FrontPoint(15.0, 35.8, 11.0), FrontPoint(20.0, 25.6, 14.1),
    ),
    "mostly still": (
        FrontPoint(6.0, 45.1, 6.9), FrontPoint(8.0, 36.9, 7.0), FrontPoint(10.0, 28.4, 7.4),
        FrontPoint(15.0, 20.9, 9.0), FrontPoint(20.0, 19.2, 8.7),
    ),
}


@dataclass(frozen=True, slots=True)
class TargetCost:
    wearer: str
    target_m: float
    fixes_per_h: float
    p95_m: float
    battery_days: float


def target_costs(model: BadgeEnergyModel, scheduled_uplinks_per_h: float, spreading_factor: int) -> list[TargetCost]:
    """Every measured target, for both kinds of wearer, in battery days of ``model``'s battery."""
    costs = []
    for wearer, front in MEASURED_FRONT.items():
        for point in front:
            uplinks_per_h = scheduled_uplinks_per_h + point.fixes_per_h
            payload = (scheduled_uplinks_per_h * SCHEDULED_PAYLOAD_BYTES
                       + point.fixes_per_h * FIX_PAYLOAD_BYTES) / uplinks_per_h
            rates = Rates(point.fixes_per_h, uplinks_per_h, payload, spreading_factor)
            costs.append(TargetCost(wearer, point.target_m, point.fixes_per_h, point.p95_m,
                                    estimated_days(model, rates)))
    return costs
