"""Accuracy benchmark: our filter against oracles and baselines across a sensor sweep.

Scenarios thesis (500 s, 1 Hz GNSS for 120 s then a fix every 240 s), shift (60 min patrol) and
fleet (60 min facility walks), each under the sensor profiles low / nominal / high / mixed
(``fusion.simulator.profiles``), 20 seeds per cell, the same simulated uplinks for every method:

- ours: the default FilterConfig, noise learnt per badge;
- oracle-tuned: the same model with Q and R set to the simulation's true values (no learning);
- oracle-known: oracle-tuned on the same walks with no gyro bias (the filter told so) and the
  true K of the walk's first style given with no uncertainty;
- fixed: today's fixed tuning (``adapt_noise=False``);
- last fix held (a plain GNSS tracker).

Each p95 real-time / smoothed and the coverage of the 95 % circle, ratios to oracle-tuned, and
the goals of issue #9 (PASS/FAIL). Definitions: docs/simulator.md ("Accuracy benchmark"). Usage:

    .venv/bin/python bench/accuracy.py [--seeds 20] [--first-seed 0] [--workers 2]
        [--scenario thesis ...] [--profile low ...] [--set FIELD=VALUE ...]

The goals are judged on seeds 0-19, the walks every change was measured on. ``--first-seed 20``
draws walks no change was ever looked at on: a held-out check that the goals were not met by
fitting those 20 draws.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.baselines import (  # noqa: E402
    FilterRun,
    filter_walked_distance_m,
    last_fix_held,
    run_filter,
    track_length_m,
)
from fusion.config import FilterConfig  # noqa: E402
from fusion.distance import StepLengths, walked_distance  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import (  # noqa: E402
    STEP_STYLES,
    STYLE_NAMES,
    Scenario,
    SensorModel,
    SimulatedWalk,
    fleet_scenario,
    shift_scenario,
    simulate,
    thesis_scenario,
)
from fusion.simulator.profiles import (  # noqa: E402
    PROFILE_NAMES,
    sensor_profile,
    step_position_sigma_m,
)
from fusion.smoother import smooth  # noqa: E402
from fusion.track import TrackPoints  # noqa: E402

FloatArray = npt.NDArray[np.float64]
FRAME = LocalFrame(-27.6, -48.52, 10.0)
START_TIME_S = 1_765_540_800
ONE_HZ_PHASE_S = 120.0
FLEET_DURATION_S = 3600.0
METHODS = ("ours", "oracle_tuned", "oracle_known", "fixed", "last_fix")
SMOOTHED_METHODS = ("ours", "oracle_tuned", "oracle_known", "fixed")
LABELS = {
    "ours": "ours",
    "oracle_tuned": "oracle-tuned",
    "oracle_known": "oracle-known",
    "fixed": "fixed tuning",
    "last_fix": "last fix held",
}
DASH = "—"
SCENARIOS = {
    "thesis": lambda seed: thesis_scenario(),
    "shift": lambda seed: shift_scenario(),
    "fleet": lambda seed: fleet_scenario(seed, FLEET_DURATION_S),
}
P95_RATIO_GOAL = 1.10
COVERAGE_GOAL = (0.90, 0.98)
NOMINAL_REGRESSION_GOAL = 1.02
DISTANCE_GOAL = 0.03
SMOOTHING_GAIN_GOAL = 0.30


@dataclass
class Errors:
    """One method's errors on one walk: per output point error, inside the 95 % circle, and
    whether a fix follows the point (the smoother can use one after it)."""

    error_m: FloatArray
    covered: npt.NDArray[np.bool_] | None
    fix_follows: npt.NDArray[np.bool_]


@dataclass
class Cell:
    """All seeds of one scenario x profile: per method, real-time and smoothed errors."""

    real_time: dict[str, list[Errors]] = field(default_factory=dict)
    smoothed: dict[str, list[Errors]] = field(default_factory=dict)
    # per seed: {style: (estimated_m, true_m)} of ours: smoothed K (the product's figure,
    # fusion.distance), real-time K and smoothed track length (information)
    distance_k: list[dict[str, tuple[float, float]]] = field(default_factory=list)
    distance_rt: list[dict[str, tuple[float, float]]] = field(default_factory=list)
    distance_sm: list[dict[str, tuple[float, float]]] = field(default_factory=list)
    learnt: list[tuple[float, float]] = field(default_factory=list)  # sigma/hacc: true, learnt
    seconds: float = 0.0


def _errors(walk: SimulatedWalk, points: TrackPoints) -> Errors:
    north, east = walk.truth.position_at(points.time_s)
    error = np.hypot(points.north_m - north, points.east_m - east)
    last_fix_s = max(u.fix_time_s for u in walk.uplinks if u.fix_time_s is not None)
    covered = None if np.all(np.isnan(points.accuracy_m)) else error <= points.accuracy_m
    return Errors(error, covered, points.time_s <= last_fix_s)


def _style_intervals(walk: SimulatedWalk) -> dict[str, list[tuple[float, float]]]:
    """Unix-time intervals after the 1 Hz phase in which the wearer walks in each style."""
    scenario = walk.scenario
    start = walk.start_time_s
    begin = start + ONE_HZ_PHASE_S
    end = start + scenario.duration_s
    intervals: dict[str, list[tuple[float, float]]] = {}
    if not scenario.styles:
        intervals[walk.wearer.default_style] = [(begin, end)]
        return intervals
    previous = 0.0
    for phase in scenario.styles:
        a, b = max(start + previous, begin), min(start + phase.until_s, end)
        if b > a:
            intervals.setdefault(phase.style, []).append((a, b))
        previous = phase.until_s
    return intervals


def _distances(
    walk: SimulatedWalk, estimate: TrackPoints | StepLengths | FloatArray
) -> dict[str, tuple[float, float]]:
    """Per style (estimated, true) walked distance over the steps ending in (a, b] of each of
    its intervals; ``estimate`` is the smoothed step lengths (``fusion.distance``), a smoothed
    track (its polyline length) or the filter's step constant per uplink (real-time K)."""
    out: dict[str, tuple[float, float]] = {}
    for style, intervals in _style_intervals(walk).items():
        if isinstance(estimate, StepLengths):
            estimated = sum(estimate.walked_m(a, b) for a, b in intervals)
        elif isinstance(estimate, TrackPoints):
            estimated = sum(track_length_m(estimate, a, b) for a, b in intervals)
        else:
            estimated = sum(
                filter_walked_distance_m(walk.uplinks, estimate, a, b) for a, b in intervals
            )
        true = sum(walk.truth.walked_distance_m(a, b) for a, b in intervals)
        out[style] = (estimated, true)
    return out


def oracle_config(base: FilterConfig, sensors: SensorModel) -> FilterConfig:
    """``base`` with Q and R set for what ``sensors`` really do, no learning.

    R: the true ratio of fix error to hacc. Q: the fixed tuning is the best for ``nominal``
    sensors (tuned with this benchmark), and its numbers also cover what the model leaves out
    (protocol v1's spreading of turns, quantisation), so each term is scaled by how much the
    sensor error it stands for differs from nominal: the step position noise by the per-step
    noise of length scatter, sway and missed / extra steps of a medium step, the heading noise by
    the gyro's angle random walk, the bias random walk by the true drift. (The literal truth,
    with nothing for the model's own errors, is an overconfident filter: shift ``low`` p95 45 m
    real-time against 26 m, coverage 0.86, on 4 seeds.)
    """
    nominal = SensorModel()
    length_m = STEP_STYLES["medium"].length_m
    position = step_position_sigma_m(sensors, length_m) / step_position_sigma_m(nominal, length_m)
    heading = sensors.gyro_arw_deg_per_sqrt_s / nominal.gyro_arw_deg_per_sqrt_s
    drift = sensors.gyro_bias_drift_deg_s_per_sqrt_s / nominal.gyro_bias_drift_deg_s_per_sqrt_s
    return dataclasses.replace(
        base,
        adapt_noise=False,
        hacc_scale=sensors.gnss_sigma_scale,
        step_position_sigma_m=base.step_position_sigma_m * position,
        position_sigma_m_per_sqrt_s=base.position_sigma_m_per_sqrt_s * position,
        step_heading_sigma_deg=base.step_heading_sigma_deg * heading,
        heading_sigma_deg_per_sqrt_s=base.heading_sigma_deg_per_sqrt_s * heading,
        gyro_bias_sigma_deg_s_per_sqrt_s=base.gyro_bias_sigma_deg_s_per_sqrt_s * drift,
    )


def _run_both(
    walk: SimulatedWalk, config: FilterConfig
) -> tuple[TrackPoints, TrackPoints, FilterRun]:
    run = run_filter(walk.uplinks, FRAME, config)
    return run.points, smooth(None, walk.uplinks, FRAME, config), run


def evaluate(args: tuple[str, str, int, dict[str, float]]) -> dict[str, object]:
    """Every method on one simulated walk (one worker task)."""
    name, profile, seed, overrides = args
    sensors = sensor_profile(profile, seed)
    scenario = dataclasses.replace(SCENARIOS[name](seed), sensors=sensors)
    walk = simulate(scenario, seed, start_time_s=START_TIME_S, frame=FRAME)
    config = FilterConfig(**overrides)
    fixed = dataclasses.replace(config, adapt_noise=False)
    oracle = oracle_config(config, sensors)
    result: dict[str, object] = {}
    for method, cfg in (("ours", config), ("fixed", fixed), ("oracle_tuned", oracle)):
        rt, sm, run = _run_both(walk, cfg)
        result[method] = (_errors(walk, rt), _errors(walk, sm))
        if method == "ours":
            result["distance"] = (
                _distances(walk, walked_distance(None, walk.uplinks, FRAME, cfg)),
                _distances(walk, run.step_constant_before), _distances(walk, sm),
            )
            result["learnt"] = (sensors.gnss_sigma_scale, run.summary["hacc_scale"])
            result["last_fix"] = (_errors(walk, last_fix_held(walk.uplinks, FRAME, rt.time_s)),
                                  None)
    result["oracle_known"] = _oracle_known(scenario, seed, oracle, walk)
    return result


def _oracle_known(
    scenario: Scenario, seed: int, oracle: FilterConfig, walk: SimulatedWalk
) -> tuple[Errors, Errors]:
    """Oracle-tuned on the same walk with the gyro bias and K known: the badge's gyro gets no
    turn-on bias and no drift (every other draw of the seed is the same, so the walk, steps and
    fixes are too), the filter is told so, and K is the true K of the walk's first style with no
    uncertainty (later style changes are still learnt from the fixes)."""
    sensors = dataclasses.replace(
        scenario.sensors, gyro_bias_min_deg_s=0.0, gyro_bias_max_deg_s=0.0,
        gyro_bias_drift_deg_s_per_sqrt_s=0.0,
    )
    known_walk = simulate(dataclasses.replace(scenario, sensors=sensors), seed,
                          start_time_s=START_TIME_S, frame=FRAME)
    first_style = scenario.styles[0].style if scenario.styles else walk.wearer.default_style
    known = dataclasses.replace(
        oracle, initial_gyro_bias_sigma_deg_s=1e-6, gyro_bias_sigma_deg_s_per_sqrt_s=1e-9,
        k_nominal=walk.wearer.k_by_style[first_style], initial_step_constant_sigma=1e-6,
    )
    rt, sm, _ = _run_both(known_walk, known)
    return _errors(known_walk, rt), _errors(known_walk, sm)


def _p95(errors: Sequence[Errors], mask: str | None = None) -> float:
    values = [e.error_m[e.fix_follows] if mask == "fix_follows" else e.error_m for e in errors]
    joined = np.concatenate(values) if values else np.empty(0)
    return float(np.percentile(joined, 95)) if joined.size else math.nan


def _coverage(errors: Sequence[Errors]) -> float:
    covered = [e.covered for e in errors if e.covered is not None]
    return float(np.concatenate(covered).mean()) if covered else math.nan


def _distance_error(per_seed: list[dict[str, tuple[float, float]]], style: str) -> float | None:
    """RMS over seeds of the relative walked-distance error of one style (None: no figure)."""
    errors = [(est - true) / true for d in per_seed if style in d
              for est, true in [d[style]] if true > 50.0]
    return float(np.sqrt(np.mean(np.square(errors)))) if errors else None


def _fmt(value: float | None, digits: int = 1) -> str:
    if value is None or math.isnan(value):
        return DASH
    return f"{value:.{digits}f}"


def collect(
    name: str, profile: str, seeds: Sequence[int], pool: multiprocessing.pool.Pool,
    overrides: dict[str, float],
) -> Cell:
    started = time.perf_counter()
    per_seed = pool.map(evaluate, [(name, profile, seed, overrides) for seed in seeds])
    cell = Cell(seconds=time.perf_counter() - started)
    for result in per_seed:
        for method in METHODS:
            rt, sm = result[method]  # type: ignore[misc]
            cell.real_time.setdefault(method, []).append(rt)
            if sm is not None:
                cell.smoothed.setdefault(method, []).append(sm)
        d_k, d_rt, d_sm = result["distance"]  # type: ignore[misc]
        cell.distance_k.append(d_k)
        cell.distance_rt.append(d_rt)
        cell.distance_sm.append(d_sm)
        cell.learnt.append(result["learnt"])  # type: ignore[arg-type]
    return cell


def print_table(cells: dict[tuple[str, str], Cell]) -> None:
    print("\n| scenario | profile | method | p95 RT m | p95 sm m | cov RT | cov sm | "
          "RT / oracle | sm / oracle |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (name, profile), cell in cells.items():
        oracle_rt = _p95(cell.real_time["oracle_tuned"])
        oracle_sm = _p95(cell.smoothed["oracle_tuned"])
        for method in METHODS:
            rt = _p95(cell.real_time[method])
            sm = _p95(cell.smoothed[method]) if method in cell.smoothed else math.nan
            cov_rt = _coverage(cell.real_time[method])
            cov_sm = _coverage(cell.smoothed[method]) if method in cell.smoothed else math.nan
            print(f"| {name} | {profile} | {LABELS[method]} | {_fmt(rt)} | {_fmt(sm)} | "
                  f"{_fmt(cov_rt, 3)} | {_fmt(cov_sm, 3)} | {_fmt(rt / oracle_rt, 2)} | "
                  f"{_fmt(sm / oracle_sm, 2)} |")


def print_goals(cells: dict[tuple[str, str], Cell]) -> tuple[int, int]:
    """Issue #9's goals, one line each; returns (met, total)."""
    verdicts: list[bool] = []

    def goal(text: str, ok: bool) -> None:
        verdicts.append(ok)
        print(f"- {'PASS' if ok else 'FAIL'} {text}")

    print()
    for (name, profile), cell in cells.items():
        where = f"{name}/{profile}:"
        for kind, errors in (("real-time", cell.real_time), ("smoothed", cell.smoothed)):
            ratio = _p95(errors["ours"]) / _p95(errors["oracle_tuned"])
            goal(f"{where} {kind} p95 {ratio:.2f} x oracle-tuned <= {P95_RATIO_GOAL}",
                 ratio <= P95_RATIO_GOAL)
            cov = _coverage(errors["ours"])
            goal(f"{where} {kind} coverage {cov:.3f} in {COVERAGE_GOAL[0]}-{COVERAGE_GOAL[1]}",
                 COVERAGE_GOAL[0] <= cov <= COVERAGE_GOAL[1])
        if profile == "nominal":
            for kind, errors in (("real-time", cell.real_time), ("smoothed", cell.smoothed)):
                ratio = _p95(errors["ours"]) / _p95(errors["fixed"])
                goal(f"{where} {kind} p95 {ratio:.3f} x fixed tuning <= {NOMINAL_REGRESSION_GOAL}",
                     ratio <= NOMINAL_REGRESSION_GOAL)
        if profile in ("low", "nominal"):
            for style in STYLE_NAMES:
                value = _distance_error(cell.distance_k, style)
                if value is None:
                    continue
                goal(f"{where} walked distance {style}, smoothed K {100 * value:.2f} % <= 3 %",
                     value <= DISTANCE_GOAL)
                for kind, per_seed in (("real-time K", cell.distance_rt),
                                       ("smoothed track", cell.distance_sm)):
                    other = _distance_error(per_seed, style)
                    print(f"  - info {where} walked distance {style}, {kind} "
                          f"{_fmt(None if other is None else 100 * other, 2)} % (not a goal: "
                          "docs/fusion.md, \"Walked distance\")")
        rt = _p95(cell.real_time["ours"], "fix_follows")
        sm = _p95(cell.smoothed["ours"], "fix_follows")
        gain = 1.0 - sm / rt
        goal(f"{where} smoothed p95 where a fix follows {sm:.1f} m is {100 * gain:.0f} % below "
             f"real-time {rt:.1f} m (>= 30 %)", gain >= SMOOTHING_GAIN_GOAL)
    met = sum(verdicts)
    return met, len(verdicts)


def print_learnt(cells: dict[tuple[str, str], Cell]) -> None:
    print("\n| scenario | profile | true sigma/hacc (mean) | learnt at the end (mean) | "
          "learnt/true - 1 (RMS) | seconds |")
    print("|---|---|---|---|---|---|")
    for (name, profile), cell in cells.items():
        true, learnt = (np.array(v) for v in zip(*cell.learnt, strict=True))
        rel = float(np.sqrt(np.mean((learnt / true - 1.0) ** 2)))
        print(f"| {name} | {profile} | {true.mean():.2f} | {learnt.mean():.2f} | "
              f"{100 * rel:.0f} % | {cell.seconds:.1f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0,
                        help="first simulator seed (20: held-out walks, see the docstring)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), action="append")
    parser.add_argument("--profile", choices=PROFILE_NAMES, action="append")
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="override a FilterConfig number for this run (tuning), e.g. --set noise_forgetting=0.98",
    )
    options = parser.parse_args()
    overrides = {}
    for item in options.set:
        key, _, value = item.partition("=")
        overrides[key] = float(value)
    FilterConfig(**overrides)  # fail early on an unknown field
    config_text = ", ".join(f"{k}={v:g}" for k, v in overrides.items()) or "defaults"
    seeds = range(options.first_seed, options.first_seed + options.seeds)
    print(f"bench/accuracy.py: {options.seeds} seeds ({seeds.start}-{seeds.stop - 1}), {options.workers} workers, "
          f"FilterConfig {config_text}")
    started = time.perf_counter()
    cells: dict[tuple[str, str], Cell] = {}
    with multiprocessing.Pool(options.workers) as pool:
        for name in options.scenario or list(SCENARIOS):
            for profile in options.profile or list(PROFILE_NAMES):
                cells[(name, profile)] = collect(name, profile, seeds, pool,
                                                 overrides)
    print_table(cells)
    print_learnt(cells)
    met, total = print_goals(cells)
    print(f"\n{met}/{total} goals met ({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
