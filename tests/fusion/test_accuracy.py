"""Accuracy regression: loose bounds (about 2x the goals of bench/accuracy.py) on a few seeds.

Not a benchmark: it is there so that a broken filter, config or simulator fails CI. The figures
the goals are judged on come from ``bench/accuracy.py`` (20 seeds, see bench/RESULTS.md).
"""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from fusion.baselines import last_fix_held, open_loop_pdr, run_filter
from fusion.config import FilterConfig
from fusion.geodesy import LocalFrame
from fusion.simulator import SimulatedWalk, shift_scenario, simulate, thesis_scenario
from fusion.track import TrackPoints

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START = 1_765_540_800
SEEDS = (1, 2, 3)  # one of each step style (STYLE_NAMES[seed % 3])


def _errors(walk: SimulatedWalk, points: TrackPoints) -> np.ndarray:
    north, east = walk.truth.position_at(points.time_s)
    return np.hypot(points.north_m - north, points.east_m - east)


@pytest.fixture(scope="module")
def thesis_walks() -> list[SimulatedWalk]:
    return [simulate(thesis_scenario(), s, start_time_s=START, frame=FRAME) for s in SEEDS]


def test_thesis_scenario_real_time_accuracy_and_coverage(
    thesis_walks: list[SimulatedWalk],
) -> None:
    errors, covered, held, pdr = [], [], [], []
    for walk in thesis_walks:
        run = run_filter(walk.uplinks, FRAME)
        error = _errors(walk, run.points)
        errors.append(error)
        covered.append(error <= run.points.accuracy_m)
        held.append(_errors(walk, last_fix_held(walk.uplinks, FRAME, run.points.time_s)))
        pdr.append(_errors(walk, open_loop_pdr(walk.uplinks, FRAME)))
        # The step constant learnt in the 1 Hz phase is the wearer's K for the style.
        true_k = walk.wearer.k_by_style[walk.wearer.default_style]
        assert run.summary["step_constant_k"] == pytest.approx(true_k, rel=0.03)
        assert run.summary["gyro_bias_deg_s"] == pytest.approx(
            walk.wearer.gyro_bias0_deg_s, abs=0.05
        )
    p95 = float(np.percentile(np.concatenate(errors), 95))
    # 2.5x the 8 m goal: 20 seeds give ~13 m, the intrinsic limit of 240 s open loop with these
    # sensors (docs/simulator.md); a broken filter is far beyond (hundreds of metres).
    assert p95 <= 2.5 * 8.0
    coverage = float(np.concatenate(covered).mean())
    assert 0.80 <= coverage <= 0.995
    assert float(np.percentile(np.concatenate(held), 95)) > 5 * p95
    assert float(np.percentile(np.concatenate(pdr), 95)) > 5 * p95


def test_thesis_configuration_is_not_better_than_fixes_at_their_own_time(
    thesis_walks: list[SimulatedWalk],
) -> None:
    """Applying each fix at its own time must not lose accuracy against the thesis' shortcut."""
    ours, thesis = [], []
    config = FilterConfig()
    for walk in thesis_walks:
        ours.append(_errors(walk, run_filter(walk.uplinks, FRAME, config).points))
        shortcut = dataclasses.replace(config, apply_fix_at_own_time=False)
        thesis.append(_errors(walk, run_filter(walk.uplinks, FRAME, shortcut).points))
    rms_ours = float(np.sqrt(np.mean(np.concatenate(ours) ** 2)))
    rms_thesis = float(np.sqrt(np.mean(np.concatenate(thesis) ** 2)))
    assert rms_ours <= 1.05 * rms_thesis


def test_shortened_shift_real_time_accuracy() -> None:
    """First 20 minutes of the shift (a style change at 15 min, stops, turns)."""
    scenario = dataclasses.replace(shift_scenario(), duration_s=1200.0)
    errors, covered = [], []
    for seed in SEEDS[:2]:
        walk = simulate(scenario, seed, start_time_s=START, frame=FRAME)
        run = run_filter(walk.uplinks, FRAME)
        error = _errors(walk, run.points)
        errors.append(error)
        covered.append(error <= run.points.accuracy_m)
    assert float(np.percentile(np.concatenate(errors), 95)) <= 2 * 20.0
    assert float(np.concatenate(covered).mean()) >= 0.80


@pytest.mark.skipif(
    importlib.util.find_spec("fusion.smoother") is None, reason="fusion.smoother not written yet"
)
def test_smoothed_thesis_track_is_accurate(thesis_walks: list[SimulatedWalk]) -> None:
    from fusion.smoother import smooth

    smoothed_errors, real_time_errors = [], []
    for walk in thesis_walks:
        smoothed = smooth(None, walk.uplinks, FRAME)
        real_time = run_filter(walk.uplinks, FRAME).points
        assert np.array_equal(smoothed.time_s, real_time.time_s)
        smoothed_errors.append(_errors(walk, smoothed))
        real_time_errors.append(_errors(walk, real_time))
    smoothed_p95 = float(np.percentile(np.concatenate(smoothed_errors), 95))
    assert smoothed_p95 <= 2 * 5.0
    assert smoothed_p95 < float(np.percentile(np.concatenate(real_time_errors), 95))
