"""The hindsight walked distance on noise-free walks: what is left is the model, not estimation.

Every sensor and GNSS error of the simulator is off (no gyro bias, drift or noise, no sway, step
length or amplitude scatter, no amplitude noise, missed or extra steps, exact fixes and courses,
no outliers or failed fixes, no turns or sway while standing), so the estimate's steps are the
truth's one to one and any error of ``fusion.distance.walked_distance`` is a mismatch between the
filter's model and what the simulated badge does (docs/fusion.md, "Walked distance"). Prints,
per scenario and style, the mean and RMS over seeds of the relative error of the distance walked
after the 1 Hz phase (120 s), with each segment's turn placed (the distance replay's default) and
spread evenly (the real-time filter's model). Usage:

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
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import (  # noqa: E402
    STYLE_NAMES,
    Scenario,
    SensorModel,
    fleet_scenario,
    shift_scenario,
    simulate,
    thesis_scenario,
)

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START_TIME_S = 1_765_540_800
ONE_HZ_PHASE_S = 120.0
NOISE_FREE = SensorModel(
    gyro_bias_min_deg_s=0.0, gyro_bias_max_deg_s=0.0, gyro_bias_drift_deg_s_per_sqrt_s=0.0,
    gyro_arw_deg_per_sqrt_s=0.0, sway_sigma_deg=0.0, step_length_sigma=0.0,
    amplitude_variation_sigma=0.0, amplitude_noise_sigma=0.0, step_period_sigma=0.0,
    missed_step_rate=0.0, extra_step_rate=0.0, gnss_sigma_scale=0.0, course_sigma_deg=0.0,
    outlier_rate=0.0, fix_failure_rate=0.0,
)


def relative_error(scenario: Scenario, seed: int, place_turns: bool) -> float:
    """(estimated - true) / true of the distance walked after the 1 Hz phase."""
    quiet = dataclasses.replace(scenario, sensors=NOISE_FREE, stand_sway_sigma_deg=0.0,
                                stand_turn_probability=0.0)
    walk = simulate(quiet, seed, start_time_s=START_TIME_S, frame=FRAME)
    config = dataclasses.replace(distance.hindsight_config(), segment_turn_place=place_turns)
    steps = distance.smoothed_step_lengths(
        walk.uplinks, distance.smooth_outliers(None, walk.uplinks, FRAME, config))
    if len(steps) != len(walk.truth.step_time_s):
        raise AssertionError("a noise-free walk must have the truth's steps")
    start, end = START_TIME_S + ONE_HZ_PHASE_S, START_TIME_S + scenario.duration_s
    return steps.walked_m(start, end) / walk.truth.walked_distance_m(start, end) - 1.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    options = parser.parse_args()
    seeds = range(options.seeds)
    cases = [(f"thesis {style}", lambda _seed, s=style: thesis_scenario(s)) for style in STYLE_NAMES]
    cases += [("shift", lambda _seed: shift_scenario()),
              ("fleet", lambda seed: fleet_scenario(seed, 3600.0))]
    print(f"bench/distance_noise_free.py: {options.seeds} seeds, error after {ONE_HZ_PHASE_S:.0f} s")
    print("| walk | turn | mean | RMS | min | max |\n|---|---|---|---|---|---|")
    for name, make in cases:
        for place_turns in (False, True):
            errors = 100.0 * np.array([relative_error(make(seed), seed, place_turns) for seed in seeds])
            print(f"| {name} | {'placed' if place_turns else 'spread'} | {errors.mean():+.2f} % | "
                  f"{np.sqrt(np.mean(errors**2)):.2f} % | {errors.min():+.2f} % | {errors.max():+.2f} % |")


if __name__ == "__main__":
    main()
