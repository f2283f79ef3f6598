"""What GNSS on demand buys: accuracy and GNSS fixes used, against the issue's fixed schedule.

The backend asks a badge for a fix (command 0x02) when its newest 95 % radius exceeds the
facility's ``accuracy_target_m`` (``app/pipeline/gnss_on_demand.py``, the same rule and rate limit run
here). A class A badge receives the request after its next uplink and then takes the fix, so
here a request after uplink ``k`` is answered by the first GNSS attempt after uplink ``k + 1``
ends (the simulated badge sends each fix at once, in a short uplink of its own).

Closed loop on simulated walks (``bench/accuracy.py``'s two scenarios, 20 seeds): each walk is
simulated with a GNSS attempt in every uplink after the dense phase (the candidates, with the
simulator's hacc noise, multipath and failures); the schedule keeps the candidates at the issue's
fix times (every 240 s), and on demand adds those the requests reach. Both columns use the same
truth and the same candidates, so they differ only in which fixes the filter gets. Printed per
target: real-time p95 and max error, 95 %-circle coverage, and GNSS fixes used per hour after the
dense phase (the badge's GNSS energy). Usage::

    .venv/bin/python bench/gnss_on_demand.py [--seeds 20] [--targets 8,10,15,20] [--workers 2]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.pipeline.gnss_on_demand import FixOnDemand  # noqa: E402
from app.settings import Settings  # noqa: E402
from fusion.ekf import BadgeFilter  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import GnssAttempts, shift_scenario, simulate_gnss_attempts, thesis_scenario  # noqa: E402
from fusion.track import TrackPoints  # noqa: E402

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START_TIME_S = 1_765_540_800
SCENARIOS = {"thesis": thesis_scenario, "shift": shift_scenario}
RECEPTION_DELAY_S = 2.0  # network server to backend, for the request rate limit


def candidates(name: str, seed: int) -> GnssAttempts:
    """The scenario's walk with a GNSS attempt in every uplink after the dense phase."""
    return simulate_gnss_attempts(SCENARIOS[name](), seed, start_time_s=START_TIME_S, frame=FRAME)


def run_closed_loop(attempts: GnssAttempts, target_m: float | None, interval_s: float) -> tuple[TrackPoints, int]:
    """Real-time points and fixes used after the dense phase; ``target_m`` None: schedule only."""
    walk = attempts.walk
    rule = FixOnDemand(Settings(_env_file=None, BADGETRACK_FIX_REQUEST_INTERVAL_S=interval_s))  # type: ignore[call-arg]
    badge_filter = BadgeFilter()
    parts, used = [], 0
    newest_accuracy_m: float | None = None
    last_request_at: datetime | None = None
    last_fix_at: datetime | None = None
    request_due_s = math.inf  # a requested fix is the first attempt after this time
    for index, candidate in enumerate(walk.uplinks):
        fix_s = candidate.fix_time_s
        answered = fix_s is not None and fix_s >= request_due_s
        if answered:
            request_due_s = math.inf
        uplink = attempts.kept(index, requested=answered)
        if uplink.fix is not None and fix_s is not None:
            last_fix_at = datetime.fromtimestamp(fix_s, UTC)
            used += fix_s >= attempts.dense_until_s
        points = badge_filter.process(uplink, FRAME).points
        parts.append(points)
        if target_m is None or uplink.end_s < attempts.dense_until_s:
            continue
        received = datetime.fromtimestamp(uplink.end_s + RECEPTION_DELAY_S, UTC)
        newest_accuracy_m = float(points.accuracy_m[-1]) if len(points) else newest_accuracy_m
        wanted = rule.wants_fix(
            active=True, target_m=target_m, newest_accuracy_m=newest_accuracy_m,
            walking=any(segment.steps for segment in uplink.segments), last_request_at=last_request_at,
            last_fix_at=last_fix_at, received_at=received,
        )
        if wanted and index + 1 < len(walk.uplinks):
            last_request_at = received
            # Class A: the badge gets the downlink after its next uplink, then takes the fix.
            request_due_s = min(request_due_s, walk.uplinks[index + 1].end_s)
    return TrackPoints.concat(parts), used


def evaluate(args: tuple[str, int, tuple[float | None, ...], float]) -> dict[float | None, tuple]:
    name, seed, targets, interval_s = args
    attempts = candidates(name, seed)
    walk = attempts.walk
    out = {}
    hours = (walk.start_time_s + walk.scenario.duration_s - attempts.dense_until_s) / 3600.0
    for target in targets:
        points, used = run_closed_loop(attempts, target, interval_s)
        north, east = walk.truth.position_at(points.time_s)
        error = np.hypot(points.north_m - north, points.east_m - east)
        out[target] = (error, error <= points.accuracy_m, used / hours)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--targets", default="8,10,15,20")
    parser.add_argument("--interval", type=float, default=Settings.model_fields["fix_request_interval_s"].default)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    targets: tuple[float | None, ...] = (None, *(float(t) for t in args.targets.split(",")))
    print(f"GNSS on demand vs the issue's schedule ({args.seeds} seeds, request interval {args.interval:g} s, "
          f"a request answered by the first GNSS attempt after the badge's next uplink)")
    for name in SCENARIOS:
        with multiprocessing.Pool(args.workers) as pool:
            results = pool.map(evaluate, [(name, seed, targets, args.interval) for seed in range(args.seeds)])
        print(f"\n{name}: real-time error over all points of all seeds")
        print(f"  {'fixes':<28} {'p95':>8} {'max':>8} {'coverage':>9} {'GNSS fixes/h':>13}")
        for target in targets:
            error = np.concatenate([r[target][0] for r in results])
            covered = np.concatenate([r[target][1] for r in results])
            per_hour = float(np.mean([r[target][2] for r in results]))
            label = "schedule (every 240 s)" if target is None else f"schedule + on demand @ {target:g} m"
            print(f"  {label:<28} {np.percentile(error, 95):>6.1f} m {error.max():>6.1f} m "
                  f"{100 * covered.mean():>7.1f} % {per_hour:>13.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
