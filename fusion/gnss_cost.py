"""What a facility's accuracy target costs: GNSS fixes per hour and battery days.

The fixes/h and p95 per target are the predicted-interval policy's (``fusion.gnss_policy``),
measured in closed loop with the simulator and the filter on two kinds of wearer: one who walks
most of the time (the 60-minute shift, standing 17 %) and one who mostly stands (standing 69 %).
That measurement takes about a minute, too slow for a request, so it is generated into
``fusion/gnss_front.py`` by ``bench/gnss_pareto.py --write-front fusion/gnss_front.py`` (20 seeds)
and read here once per process; tests/fusion/test_gnss_front_fresh.py recomputes its first seeds
from the current code and fails when the file is stale (regenerate it then). Battery days follow
from ``fusion.energy`` for the facility's battery and the badge's uplink schedule, per request:
the scheduled uplinks plus one short uplink per fix (the badge sends each fix at once).
"""

from __future__ import annotations

from dataclasses import dataclass

from fusion import gnss_front
from fusion.energy import BadgeEnergyModel, Rates, estimated_days

# Protocol v1 payloads: a 30-s uplink with two segments (6 + 2 * 7 bytes); a fix uplink with one
# segment and the fix (6 + 7 + 17).
SCHEDULED_PAYLOAD_BYTES = 20
FIX_PAYLOAD_BYTES = 30


@dataclass(frozen=True, slots=True)
class FrontPoint:
    target_m: float
    fixes_per_h: float
    p95_m: float  # real-time, over all points of the generated front's simulated walks


FRONT_SEEDS = gnss_front.SEEDS
FRONT_PROFILE = gnss_front.PROFILE
MEASURED_FRONT: dict[str, tuple[FrontPoint, ...]] = {
    wearer: tuple(FrontPoint(*row) for row in rows) for wearer, rows in gnss_front.FRONT.items()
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
