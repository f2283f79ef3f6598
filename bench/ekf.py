"""Throughput of the badge EKF against FilterPy's ExtendedKalmanFilter on the same walks.

Prints steps per second for
  - FilterPy, one badge (the test oracle of tests/fusion: the same model step by step, verified
    equal to ours to 1e-9 in the test suite and again here on the benchmark walk);
  - ours, one badge: real time (``BadgeFilter.process`` per uplink, what ingestion does) and
    replay (``BadgeFilter.process_many``: one badge's stored uplinks in one kernel call);
  - ours, batch: ``process_batch`` over N badges' stored uplinks (reprocessing a fleet), timed
    from domain records to FilterOutput objects, packing included;
  - the RTS smoother over a 24 h track;
then the ratios and the goals (>= 20x FilterPy per badge, >= 500,000 steps/s in batch on one
core). Walks come from ``fusion.simulator.fleet_scenario`` (uplink every 30 s, 1 Hz fixes for
120 s, then a fix every 240 s). Simulating is slower than filtering, so the fleet reuses
``--distinct`` simulated walks round-robin (the filter work per badge is unchanged by that).

Usage: .venv/bin/python bench/ekf.py [--badges 1000] [--distinct 50] [--hours 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# One core: numba kernels here are serial; keep numpy/BLAS from spreading too.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fusion.ekf import BadgeFilter, process_batch  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import fleet_scenario, simulate  # noqa: E402
from fusion.smoother import smooth  # noqa: E402
from fusion.uplink import Uplink  # noqa: E402
from tests.fusion._ekf_helpers import Oracle  # noqa: E402

FRAME = LocalFrame(-27.6003, -48.5184, 10.0)
START = 1_760_000_000


def steps_of(uplinks: list[Uplink]) -> int:
    return sum(segment.steps for uplink in uplinks for segment in uplink.segments)


def best_of(repeats: int, fn) -> float:  # noqa: ANN001
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--badges", type=int, default=1000)
    parser.add_argument("--distinct", type=int, default=50)
    parser.add_argument("--hours", type=float, default=1.0)
    parser.add_argument("--smooth-hours", type=float, default=24.0)
    args = parser.parse_args()

    t = time.perf_counter()
    BadgeFilter().process(Uplink(t0=START), FRAME)  # loads (or compiles) the kernel
    smooth(None, [], FRAME)
    load_s = time.perf_counter() - t

    t = time.perf_counter()
    walks = [
        simulate(fleet_scenario(i, args.hours * 3600.0), i, start_time_s=START, frame=FRAME).uplinks
        for i in range(args.distinct)
    ]
    sim_s = time.perf_counter() - t
    one = walks[0]
    n_steps = steps_of(one)
    print(f"kernel load/compile {load_s:.2f} s; simulated {args.distinct} walks of {args.hours} h in {sim_s:.1f} s")
    print(f"one badge: {len(one)} uplinks, {n_steps} steps, {sum(u.fix is not None for u in one)} fixes")

    # FilterPy, one badge.
    oracle = Oracle()

    def run_filterpy() -> None:
        nonlocal oracle
        oracle = Oracle()
        for uplink in one:
            oracle.process(uplink, FRAME)


    # Ours, one badge, real time.
    def run_realtime() -> None:
        flt = BadgeFilter()
        for uplink in one:
            flt.process(uplink, FRAME)

    # Ours, one badge, replay.
    replayed = BadgeFilter()

    def run_replay() -> None:
        nonlocal replayed
        replayed = BadgeFilter()
        replayed.process_many(one, FRAME)

    # Interleaved rounds, best of each: load bursts on a shared machine then hit all three alike
    # instead of biasing one ratio.
    filterpy_s = realtime_s = replay_s = float("inf")
    for _ in range(7):
        filterpy_s = min(filterpy_s, best_of(1, run_filterpy))
        realtime_s = min(realtime_s, best_of(3, run_realtime))
        replay_s = min(replay_s, best_of(5, run_replay))
    dx = float(np.max(np.abs(replayed.x[[0, 1, 3, 4]] - oracle.points[-1][1][[0, 1, 3, 4]])))
    dp = float(np.max(np.abs(replayed.P - oracle.points[-1][2])))

    # Ours, batch over the fleet.
    fleet = [walks[i % args.distinct] for i in range(args.badges)]
    fleet_steps = sum(steps_of(w) for w in fleet)

    def run_batch() -> None:
        process_batch([BadgeFilter() for _ in fleet], fleet, FRAME)

    batch_s = best_of(3, run_batch)

    # Smoother over a 24 h track.
    t = time.perf_counter()
    day = simulate(fleet_scenario(0, args.smooth_hours * 3600.0), 0, start_time_s=START, frame=FRAME).uplinks
    day_sim_s = time.perf_counter() - t
    n_points = len(BadgeFilter().process_many(day, FRAME).points)
    smooth_s = best_of(3, lambda: smooth(None, day, FRAME))
    day_replay_s = best_of(3, lambda: BadgeFilter().process_many(day, FRAME))

    rate = {
        "filterpy": n_steps / filterpy_s,
        "realtime": n_steps / realtime_s,
        "replay": n_steps / replay_s,
        "batch": fleet_steps / batch_s,
    }
    print()
    print("| run | steps | time | steps/s | vs FilterPy |")
    print("|---|---|---|---|---|")
    print(f"| FilterPy EKF, one badge | {n_steps} | {filterpy_s:.3f} s | {rate['filterpy']:,.0f} | 1.0x |")
    print(f"| ours, one badge, real time (process per uplink, {realtime_s / len(one) * 1e6:.1f} us/uplink) "
          f"| {n_steps} | {realtime_s:.4f} s | {rate['realtime']:,.0f} | {rate['realtime'] / rate['filterpy']:.1f}x |")
    print(f"| ours, one badge, replay (process_many) | {n_steps} | {replay_s:.4f} s | {rate['replay']:,.0f} "
          f"| {rate['replay'] / rate['filterpy']:.1f}x |")
    print(f"| ours, batch of {args.badges} badges (process_batch) | {fleet_steps} | {batch_s:.3f} s "
          f"| {rate['batch']:,.0f} | {rate['batch'] / rate['filterpy']:.1f}x |")
    print()
    print(f"FilterPy vs ours on the benchmark walk: max |dx| {dx:.1e}, max |dP| {dp:.1e}")
    print(f"smoother: {args.smooth_hours:.0f} h track, {n_points} points: replay+RTS {smooth_s:.3f} s "
          f"(filter replay alone {day_replay_s:.3f} s; simulation {day_sim_s:.1f} s)")
    print()
    goals = [
        ("per badge >= 20x FilterPy (replay)", rate["replay"] / rate["filterpy"] >= 20.0),
        ("per badge >= 20x FilterPy (real time, per uplink)", rate["realtime"] / rate["filterpy"] >= 20.0),
        ("batch >= 500,000 steps/s on one core", rate["batch"] >= 500_000.0),
        ("24 h smoothing in about a second (<= 1.5 s)", smooth_s <= 1.5),
        ("FilterPy equivalence on this walk (1e-9)",
         dx < 1e-9 and dp < 1e-9 * max(1.0, float(np.max(np.abs(replayed.P))))),
    ]
    for name, ok in goals:
        print(f"- {'PASS' if ok else 'FAIL'} {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
