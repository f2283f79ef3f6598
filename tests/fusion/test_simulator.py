"""The walk simulator: determinism, protocol validity of every uplink, error statistics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion.geodesy import LocalFrame
from fusion.simulator import (
    MAX_PAYLOAD_BYTES,
    STYLE_NAMES,
    Phase,
    Scenario,
    SimulatedWalk,
    Stand,
    Walk,
    fleet_scenario,
    shift_scenario,
    simulate,
    thesis_scenario,
)
from fusion.uplink import Uplink
from ingest.codec import decode_uplink, encode_uplink

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START = 1_765_540_800


def _walk(scenario: Scenario, seed: int) -> SimulatedWalk:
    return simulate(scenario, seed, start_time_s=START, frame=FRAME)


@pytest.fixture(scope="module")
def walks() -> list[SimulatedWalk]:
    return [
        _walk(thesis_scenario(), 0),
        _walk(thesis_scenario(), 1),
        _walk(shift_scenario(), 2),
        _walk(fleet_scenario(7, 1800.0), 3),
    ]


def _payload_size(uplink: Uplink) -> int:
    return 6 + 7 * len(uplink.segments) + 17 * (uplink.fix is not None) + 3 * (
        uplink.status is not None
    )


def test_same_seed_same_walk_different_seed_different_walk() -> None:
    a, b = _walk(thesis_scenario(), 5), _walk(thesis_scenario(), 5)
    assert a.uplinks == b.uplinks
    assert np.array_equal(a.truth.time_s, b.truth.time_s)
    assert np.array_equal(a.truth.north_m, b.truth.north_m)
    assert np.array_equal(a.truth.east_m, b.truth.east_m)
    assert a.wearer == b.wearer
    c = _walk(thesis_scenario("medium"), 6)
    d = _walk(thesis_scenario("medium"), 7)
    assert c.uplinks != d.uplinks
    assert not np.array_equal(c.truth.north_m[-10:], d.truth.north_m[-10:])


def test_every_uplink_encodes_and_decodes_to_an_equal_record(walks: list[SimulatedWalk]) -> None:
    for walk in walks:
        for uplink in walk.uplinks:
            payload = encode_uplink(uplink)
            assert len(payload) == _payload_size(uplink) <= MAX_PAYLOAD_BYTES
            assert decode_uplink(payload) == uplink


def test_field_ranges_and_segment_rules(walks: list[SimulatedWalk]) -> None:
    for walk in walks:
        for uplink in walk.uplinks:
            assert isinstance(uplink.t0, int)
            for seg in uplink.segments:
                assert 0 <= seg.steps <= 255
                ticks = round(seg.duration_s * 10)
                assert 1 <= ticks <= 65535 and seg.duration_s == ticks / 10
                assert (seg.amplitude_ms2 == 0.0) == (seg.steps == 0)
                assert 0.0 <= seg.amplitude_ms2 <= 655.35
                # Closed when the increment reaches 15 deg: it can pass 15 deg only by the
                # last 0.1 s tick's turn (at most ~9 deg in a 35 deg/step turn).
                assert abs(seg.dheading_deg) < 15.0 + 10.0
            if uplink.fix is not None:
                fix = uplink.fix
                assert 0.0 <= fix.offset_s <= uplink.duration_s + 1e-9
                assert -90 <= fix.lat <= 90 and -180 <= fix.lon <= 180
                assert round(fix.lat * 1e7) / 1e7 == fix.lat
                assert 2.0 <= fix.hacc_m <= 5.0
                assert (fix.course_deg is None) == (fix.cacc_deg is None)
                if fix.course_deg is not None:
                    assert 0.0 <= fix.course_deg < 360.0
                    assert 0 <= fix.cacc_deg <= 254  # type: ignore[operator]
            if uplink.status is not None:
                assert 0 <= uplink.status.battery_pct <= 100  # type: ignore[operator]


def test_every_segment_closes_for_a_protocol_reason(walks: list[SimulatedWalk]) -> None:
    """Inside an uplink, a segment ends only at +-15 deg, 255 steps or a start/stop of walking
    (the uplink itself closes only its last segment, which is where the next uplink starts)."""
    for walk in walks:
        transitions = np.array([t for interval in walk.truth.walking_intervals_s for t in interval])
        closures = {"heading": 0, "steps": 0, "walking": 0}
        for uplink in walk.uplinks:
            end = float(uplink.t0)
            for seg in uplink.segments[:-1]:
                end += seg.duration_s
                if abs(seg.dheading_deg) >= 15.0 - 0.005:
                    closures["heading"] += 1
                elif seg.steps == 255:
                    closures["steps"] += 1
                else:
                    # A walking transition lies within the 0.1 s tick before the boundary.
                    assert np.any(np.abs(transitions - (end - 0.05)) <= 0.051 + 1e-6), (
                        f"segment ending at {end - START:.1f} s closed without a reason: {seg}"
                    )
                    closures["walking"] += 1
        assert closures["heading"] > 0
        if walk.scenario.name == "shift":
            assert closures["walking"] > 0


def test_uplinks_are_contiguous_in_badge_time(walks: list[SimulatedWalk]) -> None:
    for walk in walks:
        uplinks = walk.uplinks
        assert uplinks[0].t0 == START
        for previous, current in zip(uplinks, uplinks[1:]):
            # t0 is the previous end rounded down to a whole second: continuity within 1 s.
            assert 0.0 <= previous.end_s - current.t0 < 1.0
        assert uplinks[-1].end_s == pytest.approx(START + walk.scenario.duration_s)


def test_back_to_back_uplinks_when_segments_do_not_fit() -> None:
    """A zig-zag with 30 s uplinks closes many segments per slot: several payloads per slot."""
    legs = tuple(Walk(10.0 * (i + 1), 10.0 * (i % 2)) for i in range(40))
    scenario = Scenario(
        name="zigzag",
        duration_s=400.0,
        start_north_m=0.0,
        start_east_m=0.0,
        legs=legs,
        fix_schedule=(Phase(math.inf, 60.0),),
        uplink_schedule=(Phase(math.inf, 30.0),),
    )
    walk = _walk(scenario, 11)
    t0s = [u.t0 for u in walk.uplinks]
    assert len(t0s) > 2 * 400 / 30  # more uplinks than slots
    assert max(len(u.segments) for u in walk.uplinks) == 6
    assert all(len(u.segments) <= 4 for u in walk.uplinks if u.fix is not None)
    for uplink in walk.uplinks:
        assert len(encode_uplink(uplink)) <= MAX_PAYLOAD_BYTES
    for previous, current in zip(walk.uplinks, walk.uplinks[1:]):
        assert 0.0 <= previous.end_s - current.t0 < 1.0


def test_truth_is_consistent_with_the_wearer(walks: list[SimulatedWalk]) -> None:
    for walk in walks:
        truth = walk.truth
        assert 0.2 <= abs(walk.wearer.gyro_bias0_deg_s) <= 0.8
        assert np.all(np.diff(truth.time_s) >= 0.0)
        assert np.all((truth.step_k >= 0.44) & (truth.step_k <= 0.58))
        expected_k = [walk.wearer.k_by_style[STYLE_NAMES[i]] for i in truth.step_style]
        assert np.allclose(truth.step_k, expected_k)
        # Step lengths follow Weinberg with the true K within the 4 % scatter.
        ratio = truth.step_length_m / (truth.step_k * truth.step_amplitude_ms2**0.25)
        assert abs(ratio.mean() - 1.0) < 0.01 and 0.03 < ratio.std() < 0.05
        # Positions move by those step lengths.
        north, east = truth.position_at(truth.step_time_s)
        moved = np.hypot(np.diff(north), np.diff(east))
        assert np.allclose(moved, truth.step_length_m[1:], atol=1e-9)
        period = np.diff(truth.step_time_s)
        walking_periods = period[period < 1.0]
        frequency = 1.0 / walking_periods.mean()
        assert 1.6 < frequency < 2.2
        speed = truth.step_length_m.sum() / sum(b - a for a, b in truth.walking_intervals_s)
        assert 1.0 < speed < 1.6


def test_thesis_walk_has_two_right_turns_and_its_schedule() -> None:
    walk = _walk(thesis_scenario("medium"), 3)
    heading_deg = np.degrees(walk.truth.heading_rad)
    assert abs(((heading_deg[1] + 180) % 360) - 180) < 1.0  # north
    assert abs(heading_deg[-1] - 180.0) < 5.0  # south at the end
    fix_offsets = [f.time_s - START for f in walk.fixes]
    assert sum(t <= 121 for t in fix_offsets) == 120
    assert [round(t) for t in fix_offsets if t > 121] in ([361], [362], [363], [364], [365], [366])
    late_t0 = [u.t0 - START for u in walk.uplinks if u.t0 - START > 130]
    assert all(t % 30 == 0 or abs(t - fix_offsets[-1]) < 31 for t in late_t0)
    # Raw gyro integral = true turn (+180 deg) + bias * time, up to drift and noise.
    raw_turn = sum(seg.dheading_deg for u in walk.uplinks for seg in u.segments)
    assert abs(raw_turn - 180.0 - walk.wearer.gyro_bias0_deg_s * 500.0) < 15.0


def test_detected_steps_close_to_true_steps(walks: list[SimulatedWalk]) -> None:
    for walk in walks:
        detected = sum(seg.steps for u in walk.uplinks for seg in u.segments)
        true = len(walk.truth.step_time_s)
        assert abs(detected - true) <= max(0.03 * true, 5)


def test_gnss_error_statistics_as_specified() -> None:
    """Over many fixes: errors with the reported hacc as sigma, 2 % outliers, 3 % failures."""
    scenario = Scenario(
        name="fixes",
        duration_s=1200.0,
        start_north_m=0.0,
        start_east_m=0.0,
        legs=(Walk(300.0, 0.0), Stand(120.0), Walk(300.0, 300.0), Walk(0.0, 0.0)),
        fix_schedule=(Phase(math.inf, 1.0),),
        uplink_schedule=(Phase(math.inf, 30.0),),
    )
    normalised: list[float] = []
    course_errors: list[float] = []
    attempts = failed = outliers = 0
    standing_with_course = 0
    for seed in range(4):
        walk = _walk(scenario, 100 + seed)
        attempts += len(walk.fixes)
        failed += sum(f.failed for f in walk.fixes)
        outliers += sum(f.outlier for f in walk.fixes)
        failed_times = {round(f.time_s, 1) for f in walk.fixes if f.failed}
        flagged = [u for u in walk.uplinks if u.fix_failed]
        assert len(flagged) == len(failed_times)
        for uplink in walk.uplinks:
            if uplink.fix is None:
                continue
            t = uplink.fix_time_s
            assert t is not None
            north, east = FRAME.to_ned(uplink.fix.lat, uplink.fix.lon, FRAME.alt0_m)
            true_n, true_e = walk.truth.position_at(t)
            error = np.array([north - true_n, east - true_e])
            if np.hypot(*error) > 20.0:
                continue  # outlier (checked by rate below)
            normalised.extend(error / uplink.fix.hacc_m)
            # (the badge sees the walk end at the next 0.1 s tick: a fix on that tick still
            # has a course over the last second)
            standing = not any(a < t <= b + 0.1 for a, b in walk.truth.walking_intervals_s)
            if uplink.fix.course_deg is not None:
                standing_with_course += standing
                if not standing:
                    back_n, back_e = walk.truth.position_at(t - 1.0)
                    true_course = math.degrees(math.atan2(true_e - back_e, true_n - back_n))
                    course_errors.append((uplink.fix.course_deg - true_course + 180) % 360 - 180)
    assert attempts > 4000
    assert 0.015 < failed / attempts < 0.045
    assert 0.01 < outliers / attempts < 0.03
    sigma = float(np.std(normalised))
    assert 0.9 < sigma < 1.1  # reported hacc is the true per-axis sigma
    assert abs(float(np.mean(normalised))) < 0.05
    assert standing_with_course == 0
    assert 3.5 < float(np.std(course_errors)) < 4.5


def test_status_now_and_then_with_slowly_draining_battery(walks: list[SimulatedWalk]) -> None:
    shift = walks[2]
    statuses = [(u.t0, u.status) for u in shift.uplinks if u.status is not None]
    assert shift.uplinks[0].status is not None
    assert 5 <= len(statuses) <= 8  # every 10 minutes in one hour
    batteries = [s.battery_pct for _, s in statuses]
    assert batteries == sorted(batteries, reverse=True)
    assert batteries[0] - batteries[-1] <= 4


def test_fleet_scenarios_stay_in_the_facility_and_differ() -> None:
    a = _walk(fleet_scenario(0, 1200.0), 0)
    b = _walk(fleet_scenario(1, 1200.0), 0)
    assert fleet_scenario(0, 1200.0) == fleet_scenario(0, 1200.0)
    for walk in (a, b):
        assert np.all(np.abs(walk.truth.north_m) < 152.0)
        assert np.all(np.abs(walk.truth.east_m) < 152.0)
        fixes = [u for u in walk.uplinks if u.fix is not None]
        assert len(fixes) >= 100  # the 1 Hz start
    assert not np.array_equal(a.truth.north_m[:50], b.truth.north_m[:50])


def test_invalid_scenarios_are_rejected() -> None:
    with pytest.raises(ValueError):
        Scenario("x", 0.0, 0.0, 0.0, (Walk(1.0, 1.0),), (Phase(1.0, 1.0),), (Phase(1.0, 1.0),))
    with pytest.raises(ValueError):
        thesis_scenario("sprint")
    with pytest.raises(ValueError):
        fleet_scenario(0, -1.0)


def test_gnss_attempts_keep_the_schedule_and_answer_requests() -> None:
    """An attempt in every uplink after the dense phase; the schedule keeps one per 240 s (the
    count a plain simulation of the scenario makes); ``kept`` strips the others unless requested."""
    from fusion.simulator import simulate_gnss_attempts

    scenario = shift_scenario()
    attempts = simulate_gnss_attempts(scenario, 3, start_time_s=START, frame=FRAME)
    uplinks = attempts.walk.uplinks
    late = [i for i, u in enumerate(uplinks) if u.fix_time_s is not None and u.fix_time_s >= attempts.dense_until_s]
    assert attempts.dense_until_s == START + 120.0
    assert len(late) > 4 * len(attempts.scheduled)  # attempts every ~30 s, scheduled every 240 s
    times = sorted(uplinks[i].fix_time_s for i in attempts.scheduled)  # type: ignore[type-var]
    # The first attempt at or after each of the schedule's times 360, 600, 840, ... s.
    for k, fix_s in enumerate(times):
        assert 0.0 <= fix_s - (START + 360.0 + 240.0 * k) < 60.0, (k, fix_s - START)
    plain = simulate(scenario, 3, start_time_s=START, frame=FRAME)
    plain_late = sum(1 for u in plain.uplinks if u.fix is not None and u.fix_time_s >= START + 120.0)
    assert abs(len(attempts.scheduled) - plain_late) <= 2, (len(attempts.scheduled), plain_late)
    for i in late[:20]:
        kept = attempts.kept(i, requested=False)
        assert (kept.fix is not None) == (i in attempts.scheduled)
        assert kept.segments == uplinks[i].segments and kept.t0 == uplinks[i].t0
        assert attempts.kept(i, requested=True) == uplinks[i]
    dense = next(i for i, u in enumerate(uplinks) if u.fix is not None)
    assert attempts.kept(dense, requested=False).fix is not None


def test_sensor_profiles_change_the_true_error_but_not_the_reported_hacc() -> None:
    from fusion.simulator import SensorModel
    from fusion.simulator.profiles import HIGH, LOW, PROFILE_NAMES, sensor_profile

    assert sensor_profile("nominal", 5) == SensorModel()  # the profile the filter is tuned on
    assert sensor_profile("mixed", 5) == sensor_profile("mixed", 5)
    assert sensor_profile("mixed", 5) != sensor_profile("mixed", 6)
    with pytest.raises(ValueError):
        sensor_profile("extreme", 0)
    reported: dict[str, float] = {}
    for profile in PROFILE_NAMES:
        hacc, ratio, truth = [], [], []
        for seed in range(6):
            sensors = sensor_profile(profile, seed)
            walk = _walk(dataclasses.replace(thesis_scenario(), sensors=sensors), seed)
            good = [f for f in walk.fixes if not f.failed and not f.outlier]
            hacc += [f.hacc_m for f in good]
            ratio += [f.error_north_m / f.hacc_m for f in good]
            truth += [sensors.gnss_sigma_scale] * len(good)
        reported[profile] = float(np.mean(hacc))
        assert 2.0 <= min(hacc) and max(hacc) <= 5.0
        # The true error / hacc follows the profile's scale (per axis, an RMS over ~700 fixes).
        assert float(np.std(ratio)) == pytest.approx(float(np.sqrt(np.mean(np.square(truth)))),
                                                     rel=0.1)
    # ... while the hacc the badge reports is the same whatever the receiver really does.
    assert max(reported.values()) - min(reported.values()) < 0.15
    assert sensor_profile("low", 3) == LOW
    for seed in range(10):
        mixed = sensor_profile("mixed", seed)
        assert LOW.step_length_sigma <= mixed.step_length_sigma <= HIGH.step_length_sigma
        assert LOW.gnss_sigma_scale <= mixed.gnss_sigma_scale <= HIGH.gnss_sigma_scale
        assert 1.0 <= sensor_profile("high", seed).gnss_sigma_scale <= 2.0
