"""Walked distance in hindsight (``fusion.distance``): every step's length from the smoothed K."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion.baselines import filter_walked_distance_m, run_filter
from fusion.config import FilterConfig
from fusion.distance import StepLengths, hindsight_config, smoothed_step_lengths, walked_distance
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.simulator import STYLE_NAMES, fleet_scenario, shift_scenario, simulate
from fusion.simulator.profiles import noise_free
from fusion.smoother import smooth, smooth_outliers
from fusion.uplink import Fix, Segment, Uplink

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START_S = 1_765_540_800
LONG_BLOCK_S = (2700.0, 3600.0)  # shift_scenario: the last 15 minutes are walked in "long"


def _shift_walk(seed: int):  # type: ignore[no-untyped-def]
    return simulate(shift_scenario(), seed, start_time_s=START_S, frame=FRAME)


def _step_count(uplinks: list[Uplink]) -> int:
    return sum(seg.steps for u in uplinks for seg in u.segments)


def test_every_step_gets_the_smoothed_k_of_its_own_point() -> None:
    walk = _shift_walk(1)
    track = smooth_outliers(None, walk.uplinks, FRAME)
    steps = smoothed_step_lengths(walk.uplinks, track)
    assert len(steps) == _step_count(walk.uplinks)
    # badge order (an uplink's t0 is whole seconds, so it may start up to 1 s before the
    # previous one ended)
    assert np.all(np.diff(steps.time_s) >= -1.0)
    # steps walked before the first fix take the first point's K; the later steps are matched
    # to the point written at their end (the kernel's output time, clamped to never go back)
    first_point_s = float(track.points.time_s[0])
    after = steps.time_s > first_point_s + 1.0
    assert after.sum() > 0.9 * len(steps)
    times = track.points.time_s
    index = np.searchsorted(times, steps.time_s[after] + 1e-6, side="right") - 1
    exact = np.abs(times[index] - steps.time_s[after]) < 1e-6
    assert exact.mean() > 0.99
    # (a point of the next uplink at the same time may follow the step's own: 1e-5 apart)
    np.testing.assert_allclose(steps.step_constant[after][exact], track.step_constant[index][exact], rtol=1e-4)
    before = steps.time_s < first_point_s
    assert before.sum() > 0
    assert np.all(steps.step_constant[before] == track.step_constant[0])
    # the K is the smoothed one: the last point's equals the real-time filter's final K
    config = FilterConfig()
    run = run_filter(walk.uplinks, FRAME, config)
    assert track.step_constant[-1] == pytest.approx(float(run.summary["step_constant_k"]), abs=1e-12)
    # and the positions of the track are smooth()'s, untouched
    np.testing.assert_array_equal(track.points.north_m, smooth(None, walk.uplinks, FRAME).north_m)


def test_hindsight_k_beats_the_real_time_k_after_a_style_change() -> None:
    # The shift's last block is a style walked for the first time: in real time its steps are
    # counted with the previous style's K until the sparse fixes (240 s apart) re-learn it.
    errors_rt, errors_sm = [], []
    for seed in range(4):
        walk = _shift_walk(seed)
        a, b = (START_S + t for t in LONG_BLOCK_S)
        true_m = walk.truth.walked_distance_m(a, b)
        run = run_filter(walk.uplinks, FRAME, FilterConfig())
        real_time_m = filter_walked_distance_m(walk.uplinks, run.step_constant_before, a, b)
        steps = walked_distance(None, walk.uplinks, FRAME)
        in_block = (steps.time_s > a) & (steps.time_s <= b)
        hindsight_m = float(steps.length_m[in_block].sum())
        errors_rt.append(real_time_m / true_m - 1.0)
        errors_sm.append(hindsight_m / true_m - 1.0)
    rms_rt = math.sqrt(np.mean(np.square(errors_rt)))
    rms_sm = math.sqrt(np.mean(np.square(errors_sm)))
    assert rms_sm < 0.03
    assert rms_sm < 0.6 * rms_rt


def test_whole_walk_distance_and_its_sigma_are_honest() -> None:
    walk = _shift_walk(5)
    steps = walked_distance(None, walk.uplinks, FRAME)
    start, end = START_S + 120.0, START_S + 3600.0
    true_m = walk.truth.walked_distance_m(start, end)
    estimate_m = steps.walked_m(start, end)
    sigma_m = steps.walked_sigma_m(start, end)
    assert 0.002 * true_m < sigma_m < 0.05 * true_m
    assert abs(estimate_m - true_m) < 3.0 * sigma_m
    assert steps.count(start, end) == int(((steps.time_s > start) & (steps.time_s <= end)).sum())


def test_sigma_adds_linearly_within_a_visit_and_in_quadrature_between_visits() -> None:
    steps = StepLengths(
        time_s=np.array([1.0, 2.0, 3.0, 4.0, 5.0]),
        step_constant=np.full(5, 0.5),
        length_m=np.full(5, 0.7),
        length_sigma_m=np.array([0.01, 0.01, 0.02, 0.02, 0.02]),
        visit=np.array([0.0, 0.0, 1.0, 1.0, 1.0]),
    )
    assert steps.walked_m() == pytest.approx(3.5)
    assert steps.walked_m(2.0, 4.0) == pytest.approx(1.4)  # (2, 4]: steps 3 and 4
    assert steps.walked_sigma_m() == pytest.approx(math.hypot(0.02, 0.06))
    assert steps.walked_sigma_m(1.0, 3.0) == pytest.approx(math.hypot(0.01, 0.02))  # steps 2, 3
    assert steps.walked_sigma_m(10.0, 20.0) == 0.0


def test_no_fix_no_distance_and_foreign_tracks_are_refused() -> None:
    walk = _shift_walk(2)
    without_fixes = [dataclasses.replace(u, fix=None) for u in walk.uplinks[:20]]
    steps = walked_distance(None, without_fixes, FRAME)
    assert len(steps) == _step_count(without_fixes)
    assert np.all(np.isnan(steps.length_m))
    track = smooth_outliers(None, walk.uplinks, FRAME)
    with pytest.raises(ValueError):
        smoothed_step_lengths(walk.uplinks[:-1], track)


def test_hindsight_config_only_changes_the_style_handling_and_the_turn_place() -> None:
    base = FilterConfig()
    config = hindsight_config(base)
    changed = {f.name for f in dataclasses.fields(base) if getattr(base, f.name) != getattr(config, f.name)}
    assert changed == {"style_change_threshold", "style_change_min_steps", "style_change_k_gain",
                       "style_change_max_k_sigma", "style_reference_steps", "segment_turn_place"}
    assert config.style_change_threshold < base.style_change_threshold
    assert config.style_change_max_k_sigma > base.style_change_max_k_sigma
    assert config.style_reference_steps > base.style_reference_steps


def test_a_style_after_a_change_gets_its_own_k_on_a_noise_free_walk() -> None:
    # Fleet walk 4 without any sensor or GNSS error walks medium, long, medium, short, long,
    # short. With the real-time filter's step-style prior in the replay (a dK opening of at most
    # 0.07 around the K of the style just left, a reference that follows 20 steps) its long
    # steps came out 3.9 % short: the first visit's K stayed near medium's, and the return to
    # long recalled medium's K, stored under a reference the segment holding the change had
    # moved towards long (docs/fusion.md, "Walked distance"). Every style is now within 1 %.
    walk = simulate(noise_free(fleet_scenario(4, 3600.0)), 4, start_time_s=START_S, frame=FRAME)
    steps = walked_distance(None, walk.uplinks, FRAME)
    truth = walk.truth
    assert len(steps) == len(truth.step_time_s)  # noise-free: the truth's steps, one to one
    after = truth.step_time_s > START_S + 120.0
    for index, style in enumerate(STYLE_NAMES):
        mask = after & (truth.step_style == index)
        error = steps.length_m[mask].sum() / truth.step_length_m[mask].sum() - 1.0
        assert abs(error) < 0.01, style


def _turn_uplinks() -> list[Uplink]:
    """A fix heading north, then one uplink: 20 straight steps whose segment the +-15 deg rule
    closed in the first step of a turn (16 deg), and the 10 steps after it, which start with the
    rest of that turn (6 deg)."""
    fix = Fix(offset_s=0.0, lat=FRAME.lat0_deg, lon=FRAME.lon0_deg, alt_m=10, hacc_m=3.0,
              course_deg=0.0, cacc_deg=2)
    return [Uplink(t0=START_S, segments=(Segment(20, 10.0, 4.0, 16.0), Segment(10, 5.0, 4.0, 6.0)),
                   fix=fix)]


def test_segment_turn_place_puts_the_turn_where_the_closing_rule_left_it() -> None:
    uplinks = _turn_uplinks()
    spread = BadgeFilter(FilterConfig()).process(uplinks[0], FRAME).points
    placed_filter = BadgeFilter(FilterConfig(segment_turn_place=True))
    placed = placed_filter.process(uplinks[0], FRAME).points
    steps = slice(1, 21)  # point 0 is the fix; then one point per step
    # spread evenly, the 16 deg bend the first segment's path towards the turn (east)
    assert spread.east_m[20] > 1.0
    # placed: the bias estimate is 0 at the first fix, so its 20 steps go straight north
    # (to the bias estimate's rounding) and the turn comes after them
    np.testing.assert_allclose(placed.east_m[steps], 0.0, atol=1e-9)
    step_m = float(placed.north_m[2] - placed.north_m[1])
    # the next segment starts with the rest of the turn: every step along 16 + 6 = 22 deg
    de = np.diff(placed.east_m[20:31])
    np.testing.assert_allclose(de, step_m * math.sin(math.radians(22.0)), rtol=1e-6)
    # the total turn is the same either way (the segments' increments), and one uplink at a time
    # (the real-time path) and a batch give the same points
    assert placed.heading_deg[-1] == pytest.approx(spread.heading_deg[-1], abs=1e-9)
    batch = BadgeFilter(FilterConfig(segment_turn_place=True)).process_many(uplinks, FRAME).points
    np.testing.assert_array_equal(batch.east_m, placed.east_m)


def test_the_distance_replay_places_the_turns() -> None:
    assert hindsight_config().segment_turn_place
    assert not FilterConfig().segment_turn_place
