"""The hindsight walked distance on noise-free walks: what is left is the model, not estimation.

Every sensor and GNSS error of the simulator is off (``fusion.simulator.profiles.noise_free``),
so the estimate's steps are the truth's one to one and any error of
``fusion.distance.walked_distance`` is a mismatch between the filter's model and what the
simulated badge does (docs/fusion.md, "Walked distance"). Prints, per scenario, the mean, RMS,
min and max over seeds of the relative error of the distance walked after the 1 Hz phase
(120 s), for the whole walk and, where the walk changes style, per step style (each step
counted in its true style), with the distance replay as it is (``hindsight_config``), with the
real-time filter's step-style prior instead (its dK opening at a change and its reference) and
with each segment's turn spread evenly (the real-time filter's model). Usage:

    .venv/bin/python bench/distance_noise_free.py [--seeds 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import fusion.distance as distance  # noqa: E402
from bench.accuracy import FRAME, ONE_HZ_PHASE_S, START_TIME_S  # noqa: E402  (the same walks' window)
from fusion.config import FilterConfig  # noqa: E402
from fusion.simulator import (  # noqa: E402
    STYLE_NAMES,
    Scenario,
    fleet_scenario,
    shift_scenario,
    simulate,
    thesis_scenario,
)
from fusion.simulator.profiles import noise_free  # noqa: E402

REAL_TIME = FilterConfig()
VARIANTS = {
    "hindsight": distance.hindsight_config(),
    "real-time style prior": dataclasses.replace(
        distance.hindsight_config(), style_change_k_gain=REAL_TIME.style_change_k_gain,
        style_change_max_k_sigma=REAL_TIME.style_change_max_k_sigma,
        style_reference_steps=REAL_TIME.style_reference_steps),
    "turn spread": dataclasses.replace(distance.hindsight_config(), segment_turn_place=False),
}


def relative_errors(scenario: Scenario, seed: int, config: FilterConfig) -> dict[str, float]:
    """(estimated - true) / true of the distance walked after the 1 Hz phase: "all" and, for a
    walk in more than one style, each style's steps (the estimate's steps are the truth's)."""
    walk = simulate(noise_free(scenario), seed, start_time_s=START_TIME_S, frame=FRAME)
    steps = distance.smoothed_step_lengths(
        walk.uplinks, distance.smooth_outliers(None, walk.uplinks, FRAME, config))
    truth = walk.truth
    if len(steps) != len(truth.step_time_s):
        raise AssertionError("a noise-free walk must have the truth's steps")
    after = truth.step_time_s > START_TIME_S + ONE_HZ_PHASE_S
    parts = {"all": after}
    styles = np.unique(truth.step_style[after])
    if styles.size > 1:
        parts.update({STYLE_NAMES[s]: after & (truth.step_style == s) for s in styles})
    return {name: float(steps.length_m[mask].sum() / truth.step_length_m[mask].sum() - 1.0)
            for name, mask in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    options = parser.parse_args()
    seeds = range(options.seeds)
    cases = [(f"thesis {style}", lambda _seed, s=style: thesis_scenario(s)) for style in STYLE_NAMES]
    cases += [("shift", lambda _seed: shift_scenario()),
              ("fleet", lambda seed: fleet_scenario(seed, 3600.0))]
    print(f"bench/distance_noise_free.py: {options.seeds} seeds, error after {ONE_HZ_PHASE_S:.0f} s")
    print("| walk | steps | replay | mean | RMS | min | max |\n|---|---|---|---|---|---|---|")
    for name, make in cases:
        per_variant = {label: [relative_errors(make(seed), seed, config) for seed in seeds]
                       for label, config in VARIANTS.items()}
        seen = {part for e in per_variant["hindsight"] for part in e}
        for part in [p for p in ("all", *STYLE_NAMES) if p in seen]:
            for label, per_seed in per_variant.items():
                errors = 100.0 * np.array([e[part] for e in per_seed if part in e])
                print(f"| {name} | {part} | {label} | {errors.mean():+.2f} % | "
                      f"{np.sqrt(np.mean(errors**2)):.2f} % | {errors.min():+.2f} % | "
                      f"{errors.max():+.2f} % |")


if __name__ == "__main__":
    main()
