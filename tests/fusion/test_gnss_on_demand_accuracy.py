"""GNSS on demand closes the loop between the filter's 95 % radius and the badge's GNSS
(bench/gnss_on_demand.py, the rule of app/pipeline/gnss_on_demand.py): on the same simulated walks and
GNSS attempts, asking for fixes beyond a 10 m target must cut the real-time p95 well below the
fixed schedule's, and spend more fixes doing so. Loose bounds on a few seeds: a broken loop (no
request answered, or requests that do not help) fails here."""

from __future__ import annotations

import numpy as np

from bench.gnss_on_demand import candidates, run_closed_loop


def test_asking_for_fixes_beyond_the_target_cuts_the_shift_p95() -> None:
    scheduled_errors, demand_errors, scheduled_fixes, demand_fixes = [], [], 0, 0
    for seed in range(3):
        attempts = candidates("shift", seed)
        walk = attempts.walk
        for target, errors in ((None, scheduled_errors), (10.0, demand_errors)):
            points, used = run_closed_loop(attempts, target, 120.0)
            north, east = walk.truth.position_at(points.time_s)
            errors.append(np.hypot(points.north_m - north, points.east_m - east))
            if target is None:
                scheduled_fixes += used
            else:
                demand_fixes += used
    scheduled_p95 = float(np.percentile(np.concatenate(scheduled_errors), 95))
    demand_p95 = float(np.percentile(np.concatenate(demand_errors), 95))
    assert demand_p95 < 0.7 * scheduled_p95, (demand_p95, scheduled_p95)
    assert demand_p95 < 15.0, demand_p95
    assert scheduled_fixes < demand_fixes < 5 * scheduled_fixes, (scheduled_fixes, demand_fixes)
