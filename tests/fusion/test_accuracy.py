"""Accuracy regression: loose bounds (about 2x the goals of bench/accuracy.py) on a few seeds.

Not a benchmark: it is there so that a broken filter, config or simulator fails CI. The figures
the goals are judged on come from ``bench/accuracy.py`` (20 seeds, see bench/RESULTS.md).
"""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from fusion.baselines import filter_walked_distance_m, last_fix_held, open_loop_pdr, run_filter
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
        # The step constant learnt in the 1 Hz phase is the wearer's K for the style: the walked
        # distance after it (real-time K x A^(1/4) per step) within 2x the 3 % goal.
        end = START + walk.scenario.duration_s
        walked = filter_walked_distance_m(walk.uplinks, run.step_constant_before, START + 120, end)
        assert walked == pytest.approx(walk.truth.walked_distance_m(START + 120, end), rel=0.06)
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


def test_a_stand_in_the_dense_phase_calibrates_the_gyro_fleet_seed_79() -> None:
    """Held-out fleet walk 79 (``nominal``; docs/fusion.md, "One zero-rate update per stand"):
    the wearer stands for 100 s of the 1 Hz phase, whose 1 s standing segments were each too
    short for a zero-rate update, so a gyro bias learnt 0.4 deg/s wrong in the first seconds
    stayed; the heading drifted 45 deg before the sparse fixes, every later fix failed the gate
    and each re-initialisation kept the wrong bias: p95 288 m real-time, 372 m smoothed, and a
    95 % circle that held the truth 29 % of the time. One update for the whole stand: 21 / 7 m
    (oracle-known, no gyro bias: 18 / 6 m)."""
    from fusion.simulator import fleet_scenario
    from fusion.simulator.profiles import sensor_profile
    from fusion.smoother import smooth

    seed = 79
    scenario = dataclasses.replace(fleet_scenario(seed, 3600.0),
                                   sensors=sensor_profile("nominal", seed))
    walk = simulate(scenario, seed, start_time_s=START, frame=FRAME)
    run = run_filter(walk.uplinks, FRAME)
    error = _errors(walk, run.points)
    smoothed = _errors(walk, smooth(None, walk.uplinks, FRAME))
    assert float(np.percentile(error, 95)) <= 2 * 25.0
    assert float(np.percentile(smoothed, 95)) <= 2 * 10.0
    assert float(np.mean(error <= run.points.accuracy_m)) >= 0.90
    assert run.summary["reinitialisations"] == 0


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


# --- the baselines themselves, on hand-made uplinks -----------------------------------------

from fusion.baselines import CIRCLE95_PER_SIGMA, expand_steps, track_length_m  # noqa: E402
from fusion.uplink import Fix, Segment, Uplink  # noqa: E402


def _fix(offset_s: float, north_m: float, east_m: float, course_deg: float | None) -> Fix:
    lat, lon = FRAME.to_geodetic(north_m, east_m)
    return Fix(offset_s, round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7, 10, 2.0, course_deg,
               None if course_deg is None else 4)


def _hand_made() -> list[Uplink]:
    return [
        Uplink(t0=START, segments=(Segment(4, 2.0, 16.0, 0.0),), fix=_fix(1.0, 10.0, 20.0, None)),
        Uplink(t0=START + 2, segments=(Segment(10, 5.0, 16.0, 90.0),),
               fix=_fix(0.0, 12.0, 20.0, 0.0)),
        Uplink(t0=START + 7, segments=(Segment(0, 3.0, 0.0, 0.0),)),
    ]


def test_expand_steps_spreads_steps_and_heading_evenly() -> None:
    uplinks = _hand_made()
    uplinks[2] = Uplink(t0=START + 7, segments=(Segment(0, 3.0, 0.0, -12.5),))
    steps = expand_steps(uplinks)
    assert len(steps.time_s) == 15
    assert np.allclose(steps.time_s[:4] - START, [0.5, 1.0, 1.5, 2.0])
    assert np.allclose(steps.time_s[4:14] - START, 2.0 + 0.5 * np.arange(1, 11))
    assert np.allclose(steps.dheading_deg, [0.0] * 4 + [9.0] * 10 + [-12.5])
    # A segment without steps still turns (the badge cuts turns into ~15 deg segments, some of
    # them between two step detections).
    assert steps.time_s[14] - START == 10.0 and not steps.is_step[14]
    assert steps.amplitude_ms2[14] == 0.0 and steps.is_step[:14].all()


def test_open_loop_pdr_starts_at_the_first_fix_with_a_course() -> None:
    track = open_loop_pdr(_hand_made(), FRAME, k=0.5)
    assert len(track) == 11  # the steps after the fix at START + 2 (the first had no course)
    assert np.array_equal(track.north_m[-1:], track.north_m[-2:-1])  # standing: no motion
    track = track.take(slice(0, 10))
    north, east = FRAME.to_ned(*FRAME.to_geodetic(12.0, 20.0))
    # 10 steps of 0.5 * 16^(1/4) = 1 m, turning 9 deg per step (mid-step heading 4.5 + 9 i deg).
    headings = np.radians(4.5 + 9.0 * np.arange(10))
    assert track.north_m[-1] == pytest.approx(north + np.cos(headings).sum(), abs=0.02)
    assert track.east_m[-1] == pytest.approx(east + np.sin(headings).sum(), abs=0.02)
    assert np.degrees(track.heading_rad[-1]) == pytest.approx(90.0)
    assert np.all(np.isnan(track.accuracy_m))


def test_last_fix_held_shows_the_latest_fix_with_the_receivers_circle() -> None:
    times = START + np.array([0.5, 1.0, 1.5, 2.5, 9.0])
    held = last_fix_held(_hand_made(), FRAME, times)
    assert np.allclose(held.time_s - START, [1.0, 1.5, 2.5, 9.0])  # nothing before the first fix
    assert np.allclose(held.north_m, [10.0, 10.0, 12.0, 12.0], atol=0.02)
    assert np.allclose(held.east_m, [20.0, 20.0, 20.0, 20.0], atol=0.02)
    assert np.allclose(held.accuracy_m, CIRCLE95_PER_SIGMA * 2.0)
    assert CIRCLE95_PER_SIGMA == pytest.approx(2.4477, abs=1e-4)


def test_walked_distance_figures() -> None:
    uplinks = _hand_made()
    k = np.array([np.nan, 0.5, 0.5])
    # Steps of the second uplink: 10 x 0.5 * 16^(1/4) = 10 m; an uninitialised K gives NaN.
    assert filter_walked_distance_m(uplinks, k, START + 2.0, START + 10.0) == pytest.approx(10.0)
    assert np.isnan(filter_walked_distance_m(uplinks, k, START, START + 10.0))
    points = TrackPoints(
        time_s=np.array([0.0, 1.0, 2.0, 3.0]) + START,
        north_m=np.array([0.0, 3.0, 3.0, 6.0]),
        east_m=np.array([0.0, 4.0, 4.0, 8.0]),
        heading_rad=np.zeros(4),
        accuracy_m=np.ones(4),
    )
    assert track_length_m(points, START + 0.5, START + 3.0) == pytest.approx(10.0)
    assert track_length_m(points, START + 3.0, START + 9.0) == 0.0


def test_noise_free_walk_is_reproduced_by_dead_reckoning_with_the_true_k() -> None:
    """Simulator and protocol semantics agree: without sensor errors, PDR from the uplinks with
    the wearer's true K and no bias ends with the true heading and follows the true walk. What
    remains is protocol v1's own loss: a segment spreads its heading increment evenly over its
    steps, so the segment in which a turn starts bends the track early (~1-2 m per 90 deg
    turn)."""
    from fusion.simulator import SensorModel

    quiet = SensorModel(
        gyro_bias_min_deg_s=0.0, gyro_bias_max_deg_s=0.0, gyro_bias_drift_deg_s_per_sqrt_s=0.0,
        gyro_arw_deg_per_sqrt_s=0.0, sway_sigma_deg=0.0, step_length_sigma=0.0,
        amplitude_variation_sigma=0.0, amplitude_noise_sigma=0.0, step_period_sigma=0.0,
        missed_step_rate=0.0, extra_step_rate=0.0, hacc_min_m=0.5, hacc_max_m=0.5,
        course_sigma_deg=0.0, outlier_rate=0.0, fix_failure_rate=0.0,
    )
    for style in ("short", "long"):
        scenario = dataclasses.replace(thesis_scenario(style), sensors=quiet)
        walk = simulate(scenario, 0, start_time_s=START, frame=FRAME)
        track = open_loop_pdr(walk.uplinks, FRAME, k=walk.wearer.k_by_style[style])
        error = _errors(walk, track)
        assert len(track) > 700
        true_heading = walk.truth.heading_rad[-1]
        assert abs((track.heading_rad[-1] - true_heading + np.pi) % (2 * np.pi) - np.pi) < 0.005
        assert float(error.max()) < 5.0
