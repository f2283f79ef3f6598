"""Accuracy benchmark: our filter (real-time and smoothed) against three baselines.

(a) the thesis scenario (500 s, two 90 deg turns, 1 Hz GNSS for 120 s then a fix every 240 s),
(b) a 60-minute shift (stops, turns, style changes; fixes every 5 s for 120 s, then every 240 s),
20 seeds each, the same simulated uplinks for every method. Figures over all output points of all
seeds; definitions in docs/simulator.md ("Accuracy benchmark"). Usage:

    .venv/bin/python bench/accuracy.py [--seeds 20] [--workers 2]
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
    THESIS_K,
    filter_walked_distance_m,
    last_fix_held,
    open_loop_pdr,
    run_filter,
    track_length_m,
)
from fusion.config import FilterConfig  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import (  # noqa: E402
    STYLE_NAMES,
    Scenario,
    SimulatedWalk,
    shift_scenario,
    simulate,
    thesis_scenario,
)
from fusion.smoother import smooth  # noqa: E402
from fusion.track import TrackPoints  # noqa: E402

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START_TIME_S = 1_765_540_800
ONE_HZ_PHASE_S = 120.0
METHODS = ("filter", "smoothed", "last_fix", "open_loop", "thesis")
LABELS = {
    "filter": "our filter (real-time)",
    "smoothed": "our filter (smoothed)",
    "last_fix": "last fix held",
    "open_loop": "open-loop PDR K=0.5",
    "thesis": "thesis config (fix at last step)",
}
DASH = "—"


@dataclass
class MethodResult:
    errors_m: list[npt.NDArray[np.float64]] = field(default_factory=list)
    covered: list[npt.NDArray[np.bool_]] = field(default_factory=list)
    # per seed: {style: (estimated_m, true_m)}
    distances: list[dict[str, tuple[float, float]]] = field(default_factory=list)


def _errors(walk: SimulatedWalk, points: TrackPoints) -> tuple[np.ndarray, np.ndarray | None]:
    north, east = walk.truth.position_at(points.time_s)
    error = np.hypot(points.north_m - north, points.east_m - east)
    if np.all(np.isnan(points.accuracy_m)):
        return error, None
    return error, error <= points.accuracy_m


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
    walk: SimulatedWalk, step_constant: npt.NDArray[np.float64]
) -> dict[str, tuple[float, float]]:
    out: dict[str, tuple[float, float]] = {}
    for style, intervals in _style_intervals(walk).items():
        estimated = sum(
            filter_walked_distance_m(walk.uplinks, step_constant, a, b) for a, b in intervals
        )
        true = sum(walk.truth.walked_distance_m(a, b) for a, b in intervals)
        out[style] = (estimated, true)
    return out


def _track_distances(walk: SimulatedWalk, points: TrackPoints) -> dict[str, tuple[float, float]]:
    out: dict[str, tuple[float, float]] = {}
    for style, intervals in _style_intervals(walk).items():
        estimated = sum(track_length_m(points, a, b) for a, b in intervals)
        true = sum(walk.truth.walked_distance_m(a, b) for a, b in intervals)
        out[style] = (estimated, true)
    return out


def evaluate(args: tuple[str, int, dict[str, float]]) -> dict[str, tuple]:
    """Run every method on one simulated walk (one worker task)."""
    name, seed, overrides = args
    scenario = SCENARIOS[name]()
    walk = simulate(scenario, seed, start_time_s=START_TIME_S, frame=FRAME)
    config = FilterConfig(**overrides)
    results: dict[str, tuple] = {}

    ours = run_filter(walk.uplinks, FRAME, config)
    results["filter"] = (*_errors(walk, ours.points), _distances(walk, ours.step_constant_before))
    smoothed = smooth(None, walk.uplinks, FRAME, config)
    results["smoothed"] = (*_errors(walk, smoothed), _track_distances(walk, smoothed))
    held = last_fix_held(walk.uplinks, FRAME, ours.points.time_s)
    results["last_fix"] = (*_errors(walk, held), None)
    pdr = open_loop_pdr(walk.uplinks, FRAME, THESIS_K)
    fixed_k = np.full(len(walk.uplinks), THESIS_K)
    results["open_loop"] = (*_errors(walk, pdr), _distances(walk, fixed_k))
    thesis_config = dataclasses.replace(config, apply_fix_at_own_time=False)
    thesis = run_filter(walk.uplinks, FRAME, thesis_config)
    results["thesis"] = (
        *_errors(walk, thesis.points), _distances(walk, thesis.step_constant_before)
    )
    results["_bound"] = _known_bias_bound(scenario, seed, config)
    # Split of our errors at the last fix: after it, no method has any GNSS left to use.
    last_fix_s = max(u.fix_time_s for u in walk.uplinks if u.fix_time_s is not None)
    results["_split"] = (
        results["filter"][0][ours.points.time_s <= last_fix_s],
        results["filter"][0][ours.points.time_s > last_fix_s],
        results["smoothed"][0][smoothed.time_s <= last_fix_s],
    )
    return results


def _known_bias_bound(
    scenario: Scenario, seed: int, config: FilterConfig
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Errors (real-time, smoothed) of our filter on the same walk with the gyro bias known.

    The badge's gyro gets no turn-on bias and no drift (every other draw of the seed is the same,
    so the walk, steps and fixes are too) and the filter is told so (b_z = 0, P0 and Q of b_z
    ~0). What remains is the information the fixes and the other sensor errors leave: a bound on
    what any better bias estimation could reach.
    """
    sensors = dataclasses.replace(
        scenario.sensors, gyro_bias_min_deg_s=0.0, gyro_bias_max_deg_s=0.0,
        gyro_bias_drift_deg_s_per_sqrt_s=0.0,
    )
    walk = simulate(dataclasses.replace(scenario, sensors=sensors), seed,
                    start_time_s=START_TIME_S, frame=FRAME)
    known = dataclasses.replace(config, initial_gyro_bias_sigma_deg_s=1e-6,
                                gyro_bias_sigma_deg_s_per_sqrt_s=1e-9)
    real_time = run_filter(walk.uplinks, FRAME, known).points
    return _errors(walk, real_time)[0], _errors(walk, smooth(None, walk.uplinks, FRAME, known))[0]


SCENARIOS = {"thesis": thesis_scenario, "shift": shift_scenario}
GOALS = {  # real-time p95, smoothed p95 (m)
    "thesis": (8.0, 5.0),
    "shift": (20.0, 8.0),
}


def _fmt(value: float | None, unit: str = "", digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return DASH
    return f"{value:.{digits}f}{unit}"


def _distance_error(result: MethodResult, style: str) -> float | None:
    """RMS over seeds of the relative walked-distance error of one style (None: no figure)."""
    errors = []
    for per_seed in result.distances:
        if style in per_seed and per_seed[style][1] > 50.0:
            estimated, true = per_seed[style]
            errors.append((estimated - true) / true)
    if not errors:
        return None
    return float(np.sqrt(np.mean(np.square(errors))))


def run(
    name: str, seeds: Sequence[int], workers: int, overrides: dict[str, float]
) -> list[tuple[str, bool]]:
    started = time.perf_counter()
    with multiprocessing.Pool(workers) as pool:
        per_seed = pool.map(evaluate, [(name, seed, overrides) for seed in seeds])
    elapsed = time.perf_counter() - started
    combined = {method: MethodResult() for method in METHODS}
    split: list[tuple] = []
    bound: list[tuple] = []
    for result in per_seed:
        split.append(result.pop("_split"))
        bound.append(result.pop("_bound"))
        for method, (errors, covered, distances) in result.items():
            combined[method].errors_m.append(errors)
            if covered is not None:
                combined[method].covered.append(covered)
            if distances is not None:
                combined[method].distances.append(distances)

    print(f"\n### ({'a' if name == 'thesis' else 'b'}) {name} scenario, {len(seeds)} seeds "
          f"({elapsed:.1f} s)\n")
    header = ["method", "RMS", "p95", "max", "coverage"] + [
        f"dist. err {style}" for style in STYLE_NAMES
    ]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    figures: dict[str, dict[str, float | None]] = {}
    for method in METHODS:
        result = combined[method]
        if not result.errors_m:
            row = [LABELS[method]] + [DASH] * (len(header) - 1)
            print("| " + " | ".join(row) + " |")
            figures[method] = {}
            continue
        errors = np.concatenate(result.errors_m)
        coverage = float(np.concatenate(result.covered).mean()) if result.covered else None
        dist = {style: _distance_error(result, style) for style in STYLE_NAMES}
        figures[method] = {
            "rms": float(np.sqrt(np.mean(errors**2))),
            "p95": float(np.percentile(errors, 95)),
            "max": float(errors.max()),
            "coverage": coverage,
            **{f"dist_{s}": v for s, v in dist.items()},
        }
        row = [
            LABELS[method],
            _fmt(figures[method]["rms"], " m"),
            _fmt(figures[method]["p95"], " m"),
            _fmt(figures[method]["max"], " m"),
            _fmt(None if coverage is None else 100 * coverage, " %"),
        ] + [_fmt(None if v is None else 100 * v, " %", 2) for v in dist.values()]
        print("| " + " | ".join(row) + " |")

    before = np.concatenate([b for b, _, _ in split])
    after = np.concatenate([a for _, a, _ in split])
    smoothed_before = [s for _, _, s in split if s is not None]
    print(
        f"\nour p95 up to the last fix: real-time {_fmt(float(np.percentile(before, 95)), ' m')}, "
        "smoothed "
        + (_fmt(float(np.percentile(np.concatenate(smoothed_before), 95)), " m")
           if smoothed_before else DASH)
        + f"; after the last fix ({100 * after.size / (after.size + before.size):.0f} % of "
        f"points, open loop for every method): {_fmt(float(np.percentile(after, 95)), ' m')}"
    )
    bound_rt = float(np.percentile(np.concatenate([b for b, _ in bound]), 95))
    bound_sm = float(np.percentile(np.concatenate([b for _, b in bound]), 95))
    print(f"bound with the gyro bias known (same walks, no gyro bias, the filter told so): "
          f"p95 real-time {_fmt(bound_rt, ' m')}, smoothed {_fmt(bound_sm, ' m')}")
    rt_goal, smooth_goal = GOALS[name]
    ours, smoothed, held = figures["filter"], figures["smoothed"], figures["last_fix"]
    verdicts: list[tuple[str, bool]] = []

    def goal(text: str, ok: bool | None) -> None:
        label = "n/a " if ok is None else ("PASS" if ok else "FAIL")
        print(f"- {label} {text}")
        if ok is not None:
            verdicts.append((f"{name}: {text}", ok))

    print()
    goal(f"real-time p95 {_fmt(ours['p95'], ' m')} <= {rt_goal:g} m", ours["p95"] <= rt_goal)
    goal(
        f"smoothed p95 {_fmt(smoothed.get('p95'), ' m')} <= {smooth_goal:g} m",
        None if not smoothed else smoothed["p95"] <= smooth_goal,
    )
    cov = ours["coverage"]
    goal(f"real-time 95 % circle coverage {_fmt(100 * cov, ' %')} in 90-98 %",
         0.90 <= cov <= 0.98)
    if smoothed and smoothed.get("coverage") is not None:
        scov = smoothed["coverage"]
        goal(f"smoothed 95 % circle coverage {_fmt(100 * scov, ' %')} in 90-98 %",
             0.90 <= scov <= 0.98)
    for style in STYLE_NAMES:
        value = ours[f"dist_{style}"]
        if value is not None:
            goal(f"walked-distance error {style}, real-time K {_fmt(100 * value, ' %', 2)} <= 3 %",
                 value <= 0.03)
    for style in STYLE_NAMES:
        value = smoothed.get(f"dist_{style}") if smoothed else None
        if value is not None:
            goal(f"walked-distance error {style}, smoothed track length "
                 f"{_fmt(100 * value, ' %', 2)} <= 3 %", value <= 0.03)
    ratio = held["p95"] / ours["p95"]
    goal(f"last-fix-held p95 {_fmt(held['p95'], ' m')} is {ratio:.1f}x ours (> 10x)", ratio > 10)
    return verdicts


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), action="append")
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="override a FilterConfig number for this run (tuning), e.g. --set gate_probability=0.9999",
    )
    options = parser.parse_args()
    overrides = {}
    for item in options.set:
        key, _, value = item.partition("=")
        overrides[key] = float(value)
    FilterConfig(**overrides)  # fail early on an unknown field
    config_text = ", ".join(f"{k}={v:g}" for k, v in overrides.items()) or "defaults"
    print(f"bench/accuracy.py: {options.seeds} seeds, {options.workers} workers, "
          f"FilterConfig {config_text}")
    verdicts: list[tuple[str, bool]] = []
    for name in options.scenario or ["thesis", "shift"]:
        verdicts += run(name, range(options.seeds), options.workers, overrides)
    failed = [text for text, ok in verdicts if not ok]
    print(f"\n{len(verdicts) - len(failed)}/{len(verdicts)} goals met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
