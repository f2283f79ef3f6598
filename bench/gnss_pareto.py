"""The accuracy/energy front of GNSS: fixed schedules against on-demand policies.

Every policy runs in a closed loop with the simulator on the same walks (``GnssAttempts``: a GNSS
attempt in every uplink after the dense phase, with the simulator's errors, outliers and
failures; a policy only chooses which attempts the badge makes, so every row sees the same truth,
sensor errors and GNSS errors). The badge is modelled as firmware would behave:

- **fixed schedule** (60, 120, 240, 480, 900 s): a fix at the first attempt at or after each
  multiple of the interval after the dense phase, whatever the wearer does;
- **0x02 on demand** (today's rule, ``FixOnDemand`` with the deployment defaults) on the 240-s
  schedule: a request after an uplink whose radius exceeds the target; class A, so the badge
  gets it after its next uplink and answers with the first attempt after that; one downlink per
  request, no budget;
- **walking clock** (a bound, not protocol v1: its firmware has no such mode): a fix at the first
  attempt after every ``N`` seconds the badge has walked, what a firmware that counts walking
  time would buy without any downlink (rows marked ``*``);
- **0x01 by prediction** (``fusion.gnss_policy.IntervalPolicy``): the badge's interval set from
  the predicted radius crossing, within the per-badge daily downlink budget; the command reaches
  the badge after its next uplink and its GNSS timer restarts then.

Scenarios: the thesis walk, the 60-minute shift, and a "mostly still" 60-minute shift (defined
here: the worker walks short legs between stands and stands ~70 % of the time); on request
(``--scenarios "mostly still 8h"``) the same over an 8-hour wear day, where the downlink budget
binds; ``--scenarios "long stands"``: a worker who walks ~12 minutes, then stands 40. Printed per row:
GNSS fixes/h and downlinks after the dense phase, real-time p95 over all points of all seeds
(the filter emits a point per step, so this is mostly a p95 while walking) and over time (each
point weighted by how long it stands for), the time share the 95 % radius is above the target,
battery days (``fusion.energy``, default badge,
``--sf``) estimated from the rates and integrated event by event (and their difference), then
both fronts and the verdict against issue #15's goals, and the dead-reckoning drift by walking
seconds since the last fix (from the 900-s schedule's long open loops: the real error and the
filter's radius), from which the fixes/h a p95 needs can be estimated. Usage::

    .venv/bin/python bench/gnss_pareto.py [--seeds 20] [--targets 8,10,15,20] [--profile nominal] [--workers 2] [--sf 7]

``--write-front fusion/gnss_front.py`` only measures the 0x01 policy's front for the facility API
(``fusion.gnss_cost``) at ``--seeds`` and writes it as a module (tests/fusion/test_gnss_front_fresh.py
fails when it no longer matches the code).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import sys
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.pipeline.gnss_on_demand import FixOnDemand  # noqa: E402
from app.settings import Settings  # noqa: E402
from fusion.downlink_budget import BudgetSettings  # noqa: E402
from fusion.ekf import BadgeFilter  # noqa: E402
from fusion.energy import (  # noqa: E402
    BadgeEnergyModel,
    Rates,
    UplinkEvent,
    estimated_days,
    integrated_days,
    usage_of,
)
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.gnss_policy import IntervalPolicy, PolicySettings  # noqa: E402
from fusion.simulator import (  # noqa: E402
    GnssAttempts,
    Scenario,
    Stand,
    StylePhase,
    Walk,
    shift_scenario,
    simulate_gnss_attempts,
    thesis_scenario,
)
from fusion.simulator.profiles import PROFILE_NAMES, sensor_profile  # noqa: E402
from fusion.track import TrackPoints  # noqa: E402

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START_TIME_S = 1_765_540_800
RECEPTION_DELAY_S = 2.0  # network server to backend
FIXED_INTERVALS_S = (60.0, 120.0, 240.0, 480.0, 900.0)
WALKING_INTERVALS_S = (60.0, 120.0, 240.0, 480.0)
STOP_INTERVALS_S = (0.0, 60.0, 120.0, 180.0, 300.0)
DRIFT_BINS_S = (1.0, 15.0, 30.0, 60.0, 90.0, 120.0, 180.0, 240.0, 360.0)  # walking seconds since the last fix
DEFAULT_SCHEDULE_S = 240.0  # the badge's interval before any command (the scenarios' schedule)
SEGMENT_BYTES, FIX_BYTES, STATUS_BYTES, HEADER_BYTES = 7, 17, 3, 6  # protocol v1

# The mostly-still shift: short legs around a work area, each followed by a stand; walking
# ~45 s a leg at ~1.3 m/s against ~105 s standing, i.e. standing ~70 % of the time.
_STILL_LOOP = (
    Walk(60.0, 0.0), Stand(150.0), Walk(60.0, 50.0), Stand(90.0), Walk(0.0, 50.0), Stand(120.0),
    Walk(0.0, 110.0), Stand(60.0), Walk(-40.0, 110.0), Stand(180.0), Walk(-40.0, 30.0), Stand(90.0),
    Walk(0.0, 0.0), Stand(60.0),
)


def mostly_still_scenario() -> Scenario:
    """The shift's schedules and style blocks, with a worker who stands ~70 % of the time."""
    shift = shift_scenario()
    return replace(shift, name="mostly still", legs=_STILL_LOOP,
                   styles=(StylePhase(1800.0, "medium"), StylePhase(math.inf, "short")))


def mostly_still_day_scenario() -> Scenario:
    """The mostly-still shift over an 8-hour wear day: the downlink budget over a whole day."""
    return replace(mostly_still_scenario(), name="mostly still, 8 h", duration_s=8 * 3600.0)


def long_stands_scenario() -> Scenario:
    """A machine operator: the shift's patrol loop without its stops (~12 minutes walking), then
    40 minutes standing, over 4 hours. Stands long enough for a downlink per walk start and stop
    to pay, which the issue's scenarios do not have."""
    shift = shift_scenario()
    walk_loop = tuple(leg for leg in shift.legs if isinstance(leg, Walk))
    return replace(shift, name="long stands", duration_s=4 * 3600.0, legs=(*walk_loop, Stand(2400.0)))


SCENARIOS = {"thesis": thesis_scenario, "shift": shift_scenario, "mostly still": mostly_still_scenario,
             "mostly still 8h": mostly_still_day_scenario, "long stands": long_stands_scenario}
DEFAULT_SCENARIOS = ("thesis", "shift", "mostly still")


@dataclass(frozen=True, slots=True)
class Policy:
    kind: str  # "fixed", "walking", "stop", "0x02", "0x01"
    value: float  # interval (fixed: clock seconds, walking and stop: walking seconds) or target (on demand)

    @property
    def label(self) -> str:
        if self.kind == "fixed":
            return f"fixed every {self.value:g} s"
        if self.kind == "walking":
            return f"every {self.value:g} s walked *"
        if self.kind == "stop":
            return f"stop after {self.value:g} s walked *"
        return f"{self.kind} {'on demand' if self.kind == '0x02' else 'predicted'} @ {self.value:g} m"


@dataclass(slots=True)
class BadgeGnss:
    """The badge's GNSS timer: a fix at the first attempt at or after ``due_s``; a 0x02 request
    makes the first attempt after ``request_s`` a fix too."""

    interval_s: float
    due_s: float
    request_s: float = math.inf

    def wants(self, fix_s: float) -> bool:
        return fix_s >= self.due_s or fix_s >= self.request_s

    def took_fix(self, fix_s: float) -> None:
        while self.due_s <= fix_s:
            self.due_s += self.interval_s
        if fix_s >= self.request_s:
            self.request_s = math.inf

    def set_interval(self, interval_s: float, at_s: float) -> None:
        self.interval_s = interval_s
        self.due_s = at_s + interval_s


@dataclass(slots=True)
class Run:
    points: TrackPoints
    fix_times_s: list[float] = field(default_factory=list)  # after the dense phase
    uplinks: list[UplinkEvent] = field(default_factory=list)  # after the dense phase
    downlinks_s: list[float] = field(default_factory=list)  # reception times of the decisions


def payload_bytes(n_segments: int, fix: bool, status: bool) -> int:
    return HEADER_BYTES + SEGMENT_BYTES * n_segments + FIX_BYTES * fix + STATUS_BYTES * status


def run_closed_loop(attempts: GnssAttempts, policy: Policy, sf: int) -> Run:
    walk = attempts.walk
    dense_until_s = attempts.dense_until_s
    interval_s = policy.value if policy.kind == "fixed" else DEFAULT_SCHEDULE_S
    badge = BadgeGnss(interval_s, math.inf if policy.kind in ("walking", "stop") else dense_until_s + interval_s)
    walked_s = 0.0  # the walking clock: walking seconds since the last fix
    badge_filter = BadgeFilter()
    rule = FixOnDemand(Settings(_env_file=None)) if policy.kind == "0x02" else None  # type: ignore[call-arg]
    predictor = (IntervalPolicy(PolicySettings(target_m=policy.value), DEFAULT_SCHEDULE_S, walk.start_time_s)
                 if policy.kind == "0x01" else None)
    run = Run(TrackPoints.empty())
    parts = []
    last_request_at: datetime | None = None
    last_fix_at: datetime | None = None
    newest_accuracy_m: float | None = None
    pending_interval_s: float | None = None  # a 0x01 waiting for the badge's next uplink
    for index, candidate in enumerate(walk.uplinks):
        fix_s = candidate.fix_time_s
        steady = candidate.end_s >= dense_until_s
        if pending_interval_s is not None and steady:
            badge.set_interval(pending_interval_s, candidate.end_s)
            pending_interval_s = None
        walked_s += sum(s.duration_s for s in candidate.segments if s.steps)
        standing = not candidate.segments or candidate.segments[-1].steps == 0
        keep = fix_s is not None and (fix_s < dense_until_s or badge.wants(fix_s)
                                      or (policy.kind == "walking" and walked_s >= policy.value)
                                      or (policy.kind == "stop" and standing and walked_s > policy.value))
        uplink = candidate if keep else replace(candidate, fix=None)
        output = badge_filter.process(uplink, FRAME)
        parts.append(output.points)
        applied_fix_s = fix_s if keep and output.fixes and output.fixes[0].accepted else None
        if keep and fix_s is not None:
            last_fix_at = datetime.fromtimestamp(fix_s, UTC)
            walked_s = 0.0
            if fix_s >= dense_until_s:
                badge.took_fix(fix_s)
                run.fix_times_s.append(fix_s)
        if steady and (keep or fix_s is None):  # an attempt the badge does not make sends nothing
            run.uplinks.append(UplinkEvent(payload_bytes(len(uplink.segments), keep, uplink.status is not None), sf))
        if index + 1 >= len(walk.uplinks):
            continue
        received_s = uplink.end_s + RECEPTION_DELAY_S
        if predictor is not None:  # from the first fix on; the badge applies it after the dense phase
            command = predictor.after_uplink(segments=uplink.segments, end_s=uplink.end_s, fix_time_s=applied_fix_s,
                                             filter_state=badge_filter, received_s=received_s)
            if command is not None:
                run.downlinks_s.append(received_s)
                pending_interval_s = float(command)
        if rule is not None and steady:
            received = datetime.fromtimestamp(received_s, UTC)
            newest_accuracy_m = float(output.points.accuracy_m[-1]) if len(output.points) else newest_accuracy_m
            if rule.wants_fix(active=True, target_m=policy.value, newest_accuracy_m=newest_accuracy_m,
                              walking=any(s.steps for s in uplink.segments), last_request_at=last_request_at,
                              last_fix_at=last_fix_at, received_at=received):
                last_request_at = received
                run.downlinks_s.append(received_s)
                badge.request_s = min(badge.request_s, walk.uplinks[index + 1].end_s)
    run.points = TrackPoints.concat(parts)
    return run


@dataclass(frozen=True, slots=True)
class Row:
    error_m: np.ndarray
    held_s: np.ndarray  # per point: the time until the next point (the error over time weighs by it)
    above_s: float  # time after the dense phase with the radius above the target
    steady_s: float
    fixes: int
    idle_fixes: int  # taken with no walking since the previous fix: a fix a better timing would save
    downlinks: int
    max_downlinks_24h: int
    days_estimated: float
    days_integrated: float
    standing_share: float  # of the walk's whole duration, from the truth
    walked_since_fix_s: np.ndarray  # per point after the dense phase: true walking seconds since the last fix
    steady_error_m: np.ndarray
    steady_radius_m: np.ndarray


def walked_s_until(intervals_s: tuple[tuple[float, float], ...], times_s: np.ndarray) -> np.ndarray:
    """True walking seconds from the walk's start up to each of ``times_s``."""
    total = np.zeros_like(times_s, dtype=np.float64)
    for start_s, end_s in intervals_s:
        total += np.clip(times_s - start_s, 0.0, end_s - start_s)
    return total


def measure(attempts: GnssAttempts, policy: Policy, target_m: float, sf: int) -> Row:
    run = run_closed_loop(attempts, policy, sf)
    walk = attempts.walk
    points = run.points
    north, east = walk.truth.position_at(points.time_s)
    error = np.hypot(points.north_m - north, points.east_m - east)
    end_s = walk.start_time_s + walk.scenario.duration_s
    steady = points.time_s >= attempts.dense_until_s
    held_s = np.diff(np.append(points.time_s, end_s))  # each point's radius holds until the next
    above_s = float(held_s[steady & (points.accuracy_m > target_m)].sum())
    steady_s = end_s - attempts.dense_until_s
    dense_fixes = [t for u in walk.uplinks if (t := u.fix_time_s) is not None and t < attempts.dense_until_s]
    usage = usage_of(steady_s, run.fix_times_s, run.uplinks, previous_fix_s=max(dense_fixes, default=None))
    model = BadgeEnergyModel()
    downlinks = np.asarray(run.downlinks_s)
    max_24h = max((int(((downlinks >= t) & (downlinks < t + 86400.0)).sum()) for t in downlinks), default=0)
    walking_s = sum(b - a for a, b in walk.truth.walking_intervals_s)
    fixes_s = np.asarray(sorted([*dense_fixes[-1:], *run.fix_times_s]))
    steady_times_s = points.time_s[steady]
    last_fix_s = fixes_s[np.maximum(np.searchsorted(fixes_s, steady_times_s, side="right") - 1, 0)]
    intervals = walk.truth.walking_intervals_s
    walked_since_fix_s = walked_s_until(intervals, steady_times_s) - walked_s_until(intervals, last_fix_s)
    idle_fixes = int((np.diff(walked_s_until(intervals, fixes_s)) < 1.0).sum())
    return Row(error, held_s, above_s, steady_s, len(run.fix_times_s), idle_fixes, len(run.downlinks_s), max_24h,
               estimated_days(model, Rates.of(usage, sf)), integrated_days(model, usage),
               1.0 - walking_s / walk.scenario.duration_s, walked_since_fix_s, error[steady],
               np.asarray(points.accuracy_m)[steady])


def evaluate(args: tuple[str, str, int, tuple[Policy, ...], float, int]) -> list[Row]:
    name, profile, seed, policies, reference_target_m, sf = args
    scenario = replace(SCENARIOS[name](), sensors=sensor_profile(profile, seed))
    attempts = simulate_gnss_attempts(scenario, seed, start_time_s=START_TIME_S, frame=FRAME)
    return [measure(attempts, p, p.value if p.kind in ("0x01", "0x02") else reference_target_m, sf) for p in policies]


@dataclass(frozen=True, slots=True)
class Point:
    policy: Policy
    fixes_per_h: float
    p95_m: float


def interpolate_fixed(front: list[Point], fixes_per_h: float) -> float | None:
    """The fixed front's p95 at ``fixes_per_h`` (linear in log fixes/h), None outside it."""
    xs = np.log([p.fixes_per_h for p in front])
    order = np.argsort(xs)
    if not xs[order][0] <= math.log(fixes_per_h) <= xs[order][-1]:
        return None
    return float(np.interp(math.log(fixes_per_h), xs[order], np.asarray([p.p95_m for p in front])[order]))


def fixes_for_p95(front: list[Point], p95_m: float) -> float | None:
    """Fixes/h the fixed front needs for ``p95_m`` (p95 falls with fixes/h), None outside it."""
    ordered = sorted(front, key=lambda p: p.p95_m)
    p95s = [p.p95_m for p in ordered]
    if not p95s[0] <= p95_m <= p95s[-1]:
        return None
    return float(math.exp(np.interp(p95_m, p95s, np.log([p.fixes_per_h for p in ordered]))))


def verdict(front: list[Point], candidate: Point) -> str:
    if candidate.fixes_per_h <= 0.0:
        return "FAIL no fixes after the dense phase"
    at_cost = interpolate_fixed(front, candidate.fixes_per_h)
    at_accuracy = fixes_for_p95(front, candidate.p95_m)
    parts = []
    if at_cost is None:
        parts.append("equal fixes/h: outside the fixed front")
    else:
        parts.append(f"equal fixes/h: p95 {100 * (1 - candidate.p95_m / at_cost):+.0f} % lower (fixed {at_cost:.1f} m)")
    if at_accuracy is None:
        best = min(front, key=lambda p: p.p95_m)
        parts.append(f"equal p95: fixed never reaches {candidate.p95_m:.1f} m (best {best.p95_m:.1f} m at "
                     f"{best.fixes_per_h:.1f}/h)" if candidate.p95_m < best.p95_m
                     else "equal p95: outside the fixed front")
    else:
        parts.append(f"equal p95: {100 * (1 - candidate.fixes_per_h / at_accuracy):+.0f} % fewer fixes "
                     f"(fixed {at_accuracy:.1f}/h)")
    met = ((at_cost is not None and candidate.p95_m <= 0.7 * at_cost)
           or (at_accuracy is not None and candidate.fixes_per_h <= 0.6 * at_accuracy)
           or (at_accuracy is None and candidate.p95_m < min(p.p95_m for p in front)
               and candidate.fixes_per_h <= 0.6 * max(p.fixes_per_h for p in front)))
    return ("PASS " if met else "FAIL ") + "; ".join(parts)


def describe(points: list[Point]) -> str:
    return ", ".join(f"{p.policy.label}: {p.p95_m:.1f} m at {p.fixes_per_h:.1f}/h" for p in points) or "no such row"


def pooled(rows: list[Row]) -> tuple[float, float]:
    """A policy's fixes/h after the dense phase and real-time p95 over all points of all seeds."""
    hours = sum(r.steady_s for r in rows) / 3600.0
    return sum(r.fixes for r in rows) / hours, float(np.percentile(np.concatenate([r.error_m for r in rows]), 95))


def p95_over_time(rows: list[Row]) -> float:
    """The real-time p95 over time rather than over points: each point's error weighted by how long
    it stands for. The filter emits a point per step and one per standing segment, so ~88 % of the
    points of the mostly-still shift are walking ones although the wearer walks 31 % of the time;
    over time, the minutes spent standing count as minutes."""
    error = np.concatenate([r.error_m for r in rows])
    weight = np.concatenate([r.held_s for r in rows])
    order = np.argsort(error)
    cumulative = np.cumsum(weight[order])
    return float(error[order][np.searchsorted(cumulative, 0.95 * cumulative[-1])])


def run_seeds(name: str, profile: str, seeds: range, policies: tuple[Policy, ...], sf: int = 7,
              workers: int = 1, reference_target_m: float = 10.0) -> list[list[Row]]:
    """Every policy on every seed of one scenario: ``result[seed][policy]``."""
    jobs = [(name, profile, seed, policies, reference_target_m, sf) for seed in seeds]
    if workers <= 1:
        return [evaluate(job) for job in jobs]
    with multiprocessing.Pool(workers) as pool:
        return pool.map(evaluate, jobs)


def print_drift(rows: list[Row], walking_share: float) -> None:
    """Dead-reckoning drift by the walking seconds since the last fix: the real error and the
    filter's 95 % radius, and what they imply for the fixes a 10 m p95 needs."""
    walked = np.concatenate([r.walked_since_fix_s for r in rows])
    error = np.concatenate([r.steady_error_m for r in rows])
    radius = np.concatenate([r.steady_radius_m for r in rows])
    print("  dead-reckoning drift by true walking seconds since the last fix (all points after the dense phase):")
    print(f"    {'walked':>11} {'points':>7} {'error p50':>10} {'error p95':>10} {'radius p50':>11}")
    edges = (0.0, *DRIFT_BINS_S, math.inf)
    for low, high in zip(edges, edges[1:]):
        inside = walked <= high if low == 0.0 else (walked > low) & (walked <= high)
        if inside.sum() < 20:
            continue
        label = f"<= {high:g} s" if low == 0.0 else f"{low:g}-{high:g} s"
        print(f"    {label:>11} {int(inside.sum()):>7} {np.median(error[inside]):>8.1f} m "
              f"{np.percentile(error[inside], 95):>8.1f} m {np.median(radius[inside]):>9.1f} m")
    # An estimate of what W walked seconds between fixes allow: fixes evenly spaced in walking
    # time, so that the points see 0..W walked seconds since their fix; the p95 of the drift over
    # them (the "stop" rows measure the same in closed loop).
    walking_s_per_h = walking_share * 3600.0
    print(f"    with a fix every W s walked ({walking_s_per_h:.0f} s walked an hour), the p95 of the drift over "
          f"0..W s walked (fixes evenly spaced in walking time):")
    spans_s = [w for w in (15.0, 30.0, 45.0, 60.0, 90.0, 120.0, 186.0, 240.0) if (walked <= w).sum() >= 20]
    print("    " + ", ".join(f"W {w:g} s ({walking_s_per_h / w:.1f}/h): {np.percentile(error[walked <= w], 95):.1f} m"
                           for w in spans_s))


FRONT_SCENARIOS = {"walking": "shift", "mostly still": "mostly still"}  # gnss_cost's wearers
FRONT_TARGETS_M = (6.0, 8.0, 10.0, 15.0, 20.0)
FRESHNESS_SEEDS = 2  # the seeds whose figures fusion/gnss_front.py keeps for its freshness test


def measure_front(seeds: range, profile: str = "nominal", workers: int = 1) -> dict[str, dict[float, list[Row]]]:
    """The 0x01 policy's rows per wearer and target, what ``fusion/gnss_front.py`` is made of."""
    policies = tuple(Policy("0x01", t) for t in FRONT_TARGETS_M)
    front = {}
    for wearer, name in FRONT_SCENARIOS.items():
        results = run_seeds(name, profile, seeds, policies, workers=workers)
        front[wearer] = {t: [r[column] for r in results] for column, t in enumerate(FRONT_TARGETS_M)}
    return front


def per_seed(row: Row) -> tuple[float, float]:
    return row.fixes / (row.steady_s / 3600.0), float(np.percentile(row.error_m, 95))


def write_front(path: Path, seeds: int, profile: str, workers: int) -> None:
    """Generate ``fusion/gnss_front.py``: the front the facility API serves, with the per-seed
    figures tests/fusion/test_gnss_front_fresh.py recomputes to catch a stale file."""
    front = measure_front(range(seeds), profile, workers)
    lines = [
        '"""GENERATED by ``bench/gnss_pareto.py --write-front`` (do not edit): the 0x01 policy\'s',
        "accuracy/energy front per wearer and accuracy target, measured in closed loop with the simulator and",
        "the filter (docs/energy.md). ``FRONT``: (target m, fixes/h, real-time p95 m) pooled over all seeds;",
        '``PER_SEED``: (fixes/h, p95 m) of the first seeds, which the freshness test recomputes."""',
        "",
        f"SEEDS = {seeds}",
        f'PROFILE = "{profile}"',
        "",
        "FRONT: dict[str, tuple[tuple[float, float, float], ...]] = {",
    ]
    for wearer, targets in front.items():
        lines.append(f'    "{wearer}": (')
        for target_m, rows in targets.items():
            fixes_per_h, p95_m = pooled(rows)
            lines.append(f"        ({target_m!r}, {round(fixes_per_h, 2)!r}, {round(p95_m, 2)!r}),")
        lines.append("    ),")
    lines += ["}", "", "PER_SEED: dict[str, dict[float, tuple[tuple[float, float], ...]]] = {"]
    for wearer, targets in front.items():
        lines.append(f'    "{wearer}": {{')
        for target_m, rows in targets.items():
            figures = ", ".join(f"({round(f, 3)!r}, {round(p, 3)!r})" for f, p in map(per_seed, rows[:FRESHNESS_SEEDS]))
            lines.append(f"        {target_m!r}: ({figures},),")
        lines.append("    },")
    lines += ["}", ""]
    path.write_text("\n".join(lines))
    print(f"wrote {path} ({seeds} seeds, profile {profile})")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--targets", default="8,10,15,20")
    parser.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS),
                        help=f"comma-separated, of: {', '.join(SCENARIOS)}")
    parser.add_argument("--profile", default="nominal", choices=PROFILE_NAMES,
                        help="sensor profile of the walks (fusion.simulator.profiles)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--sf", type=int, default=7, help="spreading factor of every uplink (125 kHz)")
    parser.add_argument("--write-front", type=Path, metavar="PATH",
                        help="only generate the facility API's front (fusion/gnss_front.py) at --seeds and exit")
    args = parser.parse_args()
    if args.write_front is not None:
        write_front(args.write_front, args.seeds, args.profile, args.workers)
        return 0
    targets = [float(t) for t in args.targets.split(",")]
    reference_target_m = 10.0  # the fixed rows' "above target" share
    policies = (*(Policy("fixed", i) for i in FIXED_INTERVALS_S), *(Policy("walking", i) for i in WALKING_INTERVALS_S),
                *(Policy("stop", i) for i in STOP_INTERVALS_S),
                *(Policy("0x02", t) for t in targets), *(Policy("0x01", t) for t in targets))
    budget = BudgetSettings()
    print(f"GNSS accuracy/energy front ({args.seeds} seeds, sensor profile {args.profile}, SF{args.sf}/125 kHz, "
          f"uplink every 30 s, "
          f"downlink budget {budget.per_day}/day; "
          f"fixed, walking and stop rows' 'above' share against {reference_target_m:g} m; * = not protocol v1, "
          f"a bound)")
    failures = 0
    for name in args.scenarios.split(","):
        results = run_seeds(name, args.profile, range(args.seeds), policies, args.sf, args.workers, reference_target_m)
        standing = float(np.mean([r[0].standing_share for r in results]))
        print(f"\n{name} (standing {100 * standing:.0f} % of the time): real-time error over all points of all "
              f"seeds; rates after the dense phase")
        print(f"  {'policy':<26} {'fixes/h':>8} {'downl./h':>8} {'max/24h':>8} {'p95':>8} {'p95 time':>8} "
              f"{'idle':>6} {'above':>7} {'days est.':>9} {'days int.':>9} {'diff':>6}")
        points: dict[Policy, Point] = {}
        over_time: dict[Policy, Point] = {}
        for column, policy in enumerate(policies):
            rows = [r[column] for r in results]
            fixes_per_h, p95 = pooled(rows)
            p95_time = p95_over_time(rows)
            idle = sum(r.idle_fixes for r in rows) / max(sum(r.fixes for r in rows), 1)
            downlinks_per_h = sum(r.downlinks for r in rows) / (sum(r.steady_s for r in rows) / 3600.0)
            above = sum(r.above_s for r in rows) / sum(r.steady_s for r in rows)
            estimated = float(np.mean([r.days_estimated for r in rows]))
            integrated = float(np.mean([r.days_integrated for r in rows]))
            difference = max(abs(r.days_estimated / r.days_integrated - 1.0) for r in rows)
            max_24h = max(r.max_downlinks_24h for r in rows)
            points[policy] = Point(policy, fixes_per_h, p95)
            over_time[policy] = Point(policy, fixes_per_h, p95_time)
            print(f"  {policy.label:<26} {fixes_per_h:>8.1f} {downlinks_per_h:>8.1f} {max_24h:>8d} {p95:>6.1f} m "
                  f"{p95_time:>6.1f} m {100 * idle:>4.0f} % {100 * above:>5.1f} % {estimated:>9.1f} {integrated:>9.1f} "
                  f"{100 * difference:>5.1f}%")
            if policy.kind == "0x01" and max_24h > budget.per_day:
                failures += 1
                print(f"  FAIL {policy.label}: {max_24h} downlinks in 24 h > budget {budget.per_day}")
            if difference > 0.10:
                failures += 1
                print(f"  FAIL {policy.label}: battery-days estimate {100 * difference:.1f} % off the integral")
        front = [points[p] for p in policies if p.kind == "fixed" and points[p].fixes_per_h > 0.0]
        print("  verdict against the fixed front (goal: >= 30 % lower p95 at equal fixes/h, or >= 40 % fewer fixes "
              "at equal p95):")
        for policy in policies:
            if policy.kind != "fixed":
                print(f"    {policy.label:<26} {verdict(front, points[policy])}")
        if name.startswith("mostly still"):
            best = [points[p] for p in policies if p.kind in ("0x01", "0x02", "fixed") and points[p].fixes_per_h <= 6.0]
            ok = any(p.p95_m <= 10.0 for p in best)
            bound = [points[p] for p in policies if p.kind in ("walking", "stop") and points[p].fixes_per_h <= 6.0]
            print(f"  {'PASS' if ok else 'FAIL'} mostly still: p95 <= 10 m with <= 6 fixes/h ({describe(best)})")
            print(f"  bound, badge-side rules at <= 6 fixes/h: {describe(bound)}")
            timed = [over_time[p] for p in policies if over_time[p].fixes_per_h <= 6.0]
            print(f"  over time (not the goal's measure), at <= 6 fixes/h: {describe(timed)}")
            cheapest = sorted((p for p in over_time.values() if p.p95_m <= 10.0), key=lambda p: p.fixes_per_h)
            print(f"  over time, the fewest fixes/h reaching 10 m: {describe(cheapest[:3])}")
        open_loop = policies.index(Policy("fixed", max(FIXED_INTERVALS_S)))
        print_drift([r[open_loop] for r in results], 1.0 - standing)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
