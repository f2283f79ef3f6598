"""Shared by the alert tests: zones drawn in a facility's local frame, and simulated walks that
cross them or follow their boundary (``fusion.simulator``, so positions carry real filter error)."""

from __future__ import annotations

import math

from app.alerts.geometry import local_rectangle
from fusion.geodesy import LocalFrame
from fusion.simulator import Phase, Scenario, SimulatedWalk, Walk, simulate

box = local_rectangle  # a rectangle in a facility's local metres, as GeoJSON


def straight_walk(frame: LocalFrame, *, start: tuple[float, float], legs: list[tuple[float, float]], seed: int,
                  start_time_s: int, duration_s: float) -> SimulatedWalk:
    """A wearer walking from ``start`` through the waypoints ``legs`` (metres), 30-s uplinks,
    1 Hz fixes for 2 minutes, then one every 60 s."""
    scenario = Scenario(
        name="alert-walk", duration_s=duration_s, start_north_m=start[0], start_east_m=start[1],
        legs=tuple(Walk(n, e) for n, e in legs),
        fix_schedule=(Phase(120.0, 1.0), Phase(math.inf, 60.0)), uplink_schedule=(Phase(math.inf, 30.0),),
        style="medium",
    )
    return simulate(scenario, seed, start_time_s=start_time_s, frame=frame)
