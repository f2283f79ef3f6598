"""The canned scenarios: the thesis walk, a one-hour shift, a fleet of facility walks."""

from __future__ import annotations

import math

import numpy as np
from numpy.random import PCG64, Generator

from fusion.simulator.scenario import (
    STYLE_NAMES,
    Leg,
    Phase,
    Scenario,
    Stand,
    StylePhase,
    Walk,
)


def thesis_scenario(style: str | None = None) -> Scenario:
    """The thesis' 500 s walk with two 90 deg turns (FUSION.md).

    GNSS fixes and uplinks every second for 120 s (a private AU915 network has no duty-cycle
    limit), then uplinks every 30 s and a fix every 240 s (t = 360 s: one late correction). The
    walk goes 200 m north, 200 m east, then south until the end; the step style is ``style`` or,
    when None, STYLE_NAMES[seed % 3] so that 20 seeds cover all three styles.
    """
    return Scenario(
        name="thesis",
        duration_s=500.0,
        start_north_m=-100.0,
        start_east_m=-100.0,
        legs=(Walk(100.0, -100.0), Walk(100.0, 100.0), Walk(-400.0, 100.0)),
        fix_schedule=(Phase(120.0, 1.0), Phase(math.inf, 240.0)),
        uplink_schedule=(Phase(120.0, 1.0), Phase(math.inf, 30.0)),
        style=style,
    )


# A patrol loop through a logistics site (local metres, ~1.06 km): long aisles with 90 deg
# corners, one 45 deg diagonal, two stops (loading dock, a desk); ~17 minutes per loop.
_SHIFT_LOOP: tuple[Leg, ...] = (
    Walk(250.0, 0.0),
    Walk(250.0, 150.0),
    Stand(60.0),
    Walk(150.0, 250.0),
    Walk(0.0, 250.0),
    Walk(0.0, 120.0),
    Stand(120.0),
    Walk(-60.0, 120.0),
    Walk(-60.0, 0.0),
    Walk(0.0, 0.0),
)


def shift_scenario() -> Scenario:
    """A 60-minute shift: a patrol loop through a site, with stops, turns and style changes.

    Fixes every 5 s for the first 120 s, then every 240 s; uplinks every 5 s for the first 120 s,
    then every 30 s. Styles in 15-minute blocks: medium, short, medium, long.
    """
    return Scenario(
        name="shift",
        duration_s=3600.0,
        start_north_m=0.0,
        start_east_m=0.0,
        legs=_SHIFT_LOOP,
        repeat_legs=True,
        fix_schedule=(Phase(120.0, 5.0), Phase(math.inf, 240.0)),
        uplink_schedule=(Phase(120.0, 5.0), Phase(math.inf, 30.0)),
        styles=(
            StylePhase(900.0, "medium"),
            StylePhase(1800.0, "short"),
            StylePhase(2700.0, "medium"),
            StylePhase(math.inf, "long"),
        ),
    )


FLEET_FACILITY_HALF_SIZE_M = 150.0
FLEET_AISLE_SPACING_M = 20.0


def fleet_scenario(index: int, duration_s: float) -> Scenario:
    """Badge ``index`` of a fleet: a random walk along the aisles of a ~300 m facility.

    Deterministic from ``index``: waypoints on a 20 m aisle grid within +-150 m of the origin,
    reached along the aisles (north-south first, then east-west), a stop of 10-120 s at about a
    third of them, style blocks of 5-20 minutes. Uplink every 30 s; 1 Hz fixes for the first
    120 s (each sent at once, so uplinks are 1 Hz then too), then a fix every 240 s.
    """
    if duration_s <= 0.0:
        raise ValueError("duration_s must be positive")
    rng = Generator(PCG64([index, 0x5EED_F1EE]))
    grid = np.arange(
        -FLEET_FACILITY_HALF_SIZE_M, FLEET_FACILITY_HALF_SIZE_M + 1e-9, FLEET_AISLE_SPACING_M
    )
    n, e = float(rng.choice(grid)), float(rng.choice(grid))
    start = (n, e)
    legs: list[Leg] = []
    expected_s = 0.0
    while expected_s < duration_s + 60.0:
        target_n, target_e = float(rng.choice(grid)), float(rng.choice(grid))
        if target_n == n and target_e == e:
            continue
        if target_n != n:
            legs.append(Walk(target_n, e))
        if target_e != e:
            legs.append(Walk(target_n, target_e))
        expected_s += (abs(target_n - n) + abs(target_e - e)) / 1.3
        n, e = target_n, target_e
        if rng.random() < 0.35:
            stand = float(rng.uniform(10.0, 120.0))
            legs.append(Stand(stand))
            expected_s += stand
    styles: list[StylePhase] = []
    t = 0.0
    while t < duration_s:
        t += float(rng.uniform(300.0, 1200.0))
        until = t if t < duration_s else math.inf
        styles.append(StylePhase(until, STYLE_NAMES[int(rng.integers(3))]))
    return Scenario(
        name=f"fleet-{index}",
        duration_s=float(duration_s),
        start_north_m=start[0],
        start_east_m=start[1],
        legs=tuple(legs),
        fix_schedule=(Phase(120.0, 1.0), Phase(math.inf, 240.0)),
        uplink_schedule=(Phase(math.inf, 30.0),),
        styles=tuple(styles),
    )
