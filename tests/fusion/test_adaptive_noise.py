"""Noise learnt per badge (docs/fusion.md, "Noise learnt per badge"): a loose regression on a few
seeds of the ``low`` and ``high`` sensor profiles, and the bounds that keep it sane.

Not the benchmark (bench/accuracy.py, 20 seeds per profile): it is there so that an adaptation
that diverges, sticks at a bound or stops learning fails CI.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusion.baselines import run_filter
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.simulator import Scenario, SimulatedWalk, shift_scenario, simulate, thesis_scenario
from fusion.simulator.profiles import sensor_profile
from fusion.smoother import smooth
from fusion.track import TrackPoints
from fusion.uplink import Segment, Uplink

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START = 1_765_540_800
CASES = [("thesis", p, s) for p in ("low", "high") for s in (1, 2, 3)] + [
    ("shift", p, s) for p in ("low", "high") for s in (1, 2)
]


def _walk(name: str, profile: str, seed: int) -> SimulatedWalk:
    scenario: Scenario = thesis_scenario() if name == "thesis" else shift_scenario()
    scenario = dataclasses.replace(scenario, sensors=sensor_profile(profile, seed))
    return simulate(scenario, seed, start_time_s=START, frame=FRAME)


def _errors(walk: SimulatedWalk, points: TrackPoints) -> np.ndarray:
    north, east = walk.truth.position_at(points.time_s)
    return np.hypot(points.north_m - north, points.east_m - east)


@pytest.mark.parametrize("profile", ["low", "high"])
def test_learnt_noise_matches_the_sensors_and_the_circle_stays_honest(profile: str) -> None:
    errors: dict[str, list[np.ndarray]] = {"ours": [], "oracle": [], "ours_sm": [], "oracle_sm": []}
    covered = []
    for name, case_profile, seed in CASES:
        if case_profile != profile:
            continue
        walk = _walk(name, profile, seed)
        true_scale = walk.scenario.sensors.gnss_sigma_scale
        ours = run_filter(walk.uplinks, FRAME)
        learnt = ours.summary["hacc_scale"]
        assert isinstance(learnt, float)
        # Within 35 % of the truth (20 seeds: 4-18 % RMS, bench/RESULTS.md), never at a bound.
        assert learnt == pytest.approx(true_scale, rel=0.35), (name, seed)
        assert 0.4 < learnt < 3.0
        oracle = FilterConfig(adapt_noise=False, hacc_scale=true_scale)
        error = _errors(walk, ours.points)
        errors["ours"].append(error)
        covered.append(error <= ours.points.accuracy_m)
        errors["oracle"].append(_errors(walk, run_filter(walk.uplinks, FRAME, oracle).points))
        errors["ours_sm"].append(_errors(walk, smooth(None, walk.uplinks, FRAME)))
        errors["oracle_sm"].append(_errors(walk, smooth(None, walk.uplinks, FRAME, oracle)))
    p95 = {k: float(np.percentile(np.concatenate(v), 95)) for k, v in errors.items()}
    # Loose: 1.25x the oracle told the true hacc scale (goal 1.10 over 20 seeds); a diverging
    # adaptation is far beyond, so is one stuck at a bound (coverage too).
    assert p95["ours"] <= 1.25 * p95["oracle"]
    assert p95["ours_sm"] <= 1.25 * p95["oracle_sm"]
    assert 0.85 <= float(np.concatenate(covered).mean()) <= 0.995


def test_learnt_scale_is_bounded_when_hacc_is_far_off() -> None:
    for scale, bound in ((12.0, 3.0), (0.05, 0.4)):
        sensors = dataclasses.replace(sensor_profile("nominal", 0), gnss_sigma_scale=scale,
                                      outlier_rate=0.0)
        walk = simulate(dataclasses.replace(thesis_scenario(), sensors=sensors), 1,
                        start_time_s=START, frame=FRAME)
        run = run_filter(walk.uplinks, FRAME)
        assert run.summary["hacc_scale"] == pytest.approx(bound)


def test_learnt_scale_survives_the_checkpoint_and_does_not_move_without_fixes() -> None:
    walk = _walk("thesis", "low", 1)
    flt = BadgeFilter()
    for uplink in walk.uplinks[:150]:  # the 1 Hz phase: the scale is learnt
        flt.process(uplink, FRAME)
    learnt = flt.summary()["hacc_scale"]
    assert learnt == pytest.approx(0.6, rel=0.3)
    restored = BadgeFilter.from_bytes(flt.to_bytes())
    assert restored.summary()["hacc_scale"] == learnt
    # An hour standing, no fixes: nothing to learn from, the scale stays.
    t0 = int(restored.time_s or 0)
    for i in range(120):
        restored.process(Uplink(t0=t0 + 30 * i, segments=(Segment(0, 30.0, 0.0, 0.5),)), FRAME)
    assert restored.summary()["hacc_scale"] == learnt


def test_fixed_tuning_ignores_what_the_fixes_say() -> None:
    walk = _walk("thesis", "high", 2)
    fixed = run_filter(walk.uplinks, FRAME, FilterConfig(adapt_noise=False, hacc_scale=1.5))
    assert fixed.summary["hacc_scale"] == pytest.approx(1.5)
