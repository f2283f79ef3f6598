"""Fixes on a schedule and fixes on request, from the same draws."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from fusion.geodesy import LocalFrame
from fusion.simulator.scenario import Phase, Scenario
from fusion.simulator.simulation import SimulatedWalk, simulate
from fusion.uplink import Uplink


@dataclass(frozen=True, slots=True)
class GnssAttempts:
    """A walk simulated with a GNSS attempt in every uplink after its dense fix phase, and which
    of those attempts the scenario's own (sparse) schedule would make.

    Fixes on request (the backend's command 0x02) are then other attempts of the same walk: a
    run that keeps the scheduled ones and a run that also keeps requested ones see the same
    truth, the same sensor errors and the same GNSS errors, and differ only in the fixes the
    filter gets (bench/gnss_on_demand.py; the demo's badges answer requests the same way).
    """

    walk: SimulatedWalk
    dense_until_s: float  # unix time: every fix before it is the dense phase's, always kept
    scheduled: frozenset[int]  # indices of the uplinks whose attempt the sparse schedule makes

    def kept(self, index: int, requested: bool) -> Uplink:
        """Uplink ``index`` as the badge sends it: its attempt kept if dense, scheduled or
        ``requested``, else without a fix."""
        uplink = self.walk.uplinks[index]
        fix_s = uplink.fix_time_s
        if fix_s is None or fix_s < self.dense_until_s or index in self.scheduled or requested:
            return uplink
        return replace(uplink, fix=None)


def simulate_gnss_attempts(
    scenario: Scenario, seed: int, *, start_time_s: int, frame: LocalFrame
) -> GnssAttempts:
    """``scenario`` (a dense fix phase, then fixes every ``interval``) with an attempt in every
    uplink after the dense phase; the schedule keeps the first attempt at or after each of its
    fix times."""
    dense, *_, sparse = scenario.fix_schedule
    uplink_interval_s = scenario.uplink_schedule[-1].interval_s
    attempts = replace(scenario, fix_schedule=(dense, Phase(math.inf, uplink_interval_s)))
    walk = simulate(attempts, seed, start_time_s=start_time_s, frame=frame)
    dense_until_s = start_time_s + dense.until_s
    scheduled: set[int] = set()
    due_s = dense_until_s + sparse.interval_s
    for index, uplink in enumerate(walk.uplinks):
        fix_s = uplink.fix_time_s
        if fix_s is not None and fix_s >= due_s:
            scheduled.add(index)
            while due_s <= fix_s:
                due_s += sparse.interval_s
    return GnssAttempts(walk, dense_until_s, frozenset(scheduled))
