"""Model additions beyond FUSION.md (docs/fusion.md, "Model additions"): ZARU, step-style
change and the step constant remembered per style, turn-induced position noise, course dropped
at the gate, older checkpoint versions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion import _kernel as K
from fusion.config import FilterConfig
from fusion.ekf import _CHECKPOINT_V1, _CHECKPOINT_V2, _CHECKPOINT_V3, BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.simulator import Phase, Scenario, Stand, Walk, simulate
from fusion.uplink import Fix, Segment, Uplink
from tests.fusion._ekf_helpers import FRAME, make_walk

T0 = 1_760_000_000


def _fix_at(north: float, east: float, offset_s: float = 0.0, course_deg: float | None = 0.0) -> Fix:
    lat, lon = FRAME.to_geodetic(north, east)
    return Fix(offset_s, lat, lon, int(FRAME.alt0_m), 3.0, course_deg, None if course_deg is None else 4)


def _started(config: FilterConfig | None = None) -> BadgeFilter:
    f = BadgeFilter(config)
    f.process(Uplink(t0=T0, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(0, 0)), FRAME)
    return f


def test_zero_rate_update_learns_the_bias_of_a_standing_wearer_and_rejects_a_turn() -> None:
    bias_deg_s = 0.5
    f = _started()
    heading_before = math.degrees(f.x[2])
    for k in range(6):  # 6 x 30 s standing, the raw gyro integral is bias * duration
        f.process(Uplink(t0=T0 + 1 + 30 * k, segments=(Segment(0, 30.0, 0.0, bias_deg_s * 30.0),)), FRAME)
    s = f.summary()
    assert s["zero_rate_updates"] == 6 and s["zero_rate_rejected"] == 0
    # prior sigma 1 deg/s; six 30 s segments with a 3 deg body-rotation sigma each: ~0.04 deg/s
    assert s["gyro_bias_deg_s"] == pytest.approx(bias_deg_s, abs=0.05)
    assert s["gyro_bias_sigma_deg_s"] < 0.06
    # the heading follows through the psi-b_z cross-covariance: no drift from the bias
    assert abs(((math.degrees(f.x[2]) - heading_before + 180) % 360) - 180) < 2.0
    # A 90 deg turn in place within 5 s is no zero rate: rejected, the heading turns with it.
    bias_before = f.x[3]
    f.process(Uplink(t0=T0 + 181, segments=(Segment(0, 5.0, 0.0, 90.0 + bias_deg_s * 5.0),)), FRAME)
    assert f.summary()["zero_rate_rejected"] == 1 and f.x[3] == bias_before
    assert math.degrees(f.x[2]) == pytest.approx((heading_before + 90.0) % 360, abs=3.0)
    # switched off: no update at all
    g = _started(FilterConfig(zero_rate_update=False))
    g.process(Uplink(t0=T0 + 1, segments=(Segment(0, 30.0, 0.0, 15.0),)), FRAME)
    assert g.summary()["zero_rate_updates"] == 0 and g.x[3] == 0.0


def test_short_pauses_between_steps_are_no_zero_rate_measurement() -> None:
    f = _started()
    f.process(Uplink(t0=T0 + 1, segments=(Segment(0, 1.5, 0.0, 10.0),)), FRAME)
    assert f.summary()["zero_rate_updates"] == 0 and f.summary()["zero_rate_rejected"] == 0


def _walking(f: BadgeFilter, t0: int, amplitude: float, n_uplinks: int) -> None:
    for k in range(n_uplinks):
        f.process(Uplink(t0=t0 + 10 * k, segments=(Segment(20, 10.0, amplitude, 0.0),)), FRAME)


def test_step_style_change_opens_the_step_constant_only_when_the_amplitude_jumps() -> None:
    f = _started()
    _walking(f, T0 + 1, 4.0, 10)  # steady walking: the reference settles, no change detected
    assert f.summary()["step_style_changes"] == 0
    p_dk = f.P[4, 4]
    steady = BadgeFilter.from_bytes(f.to_bytes())
    _walking(steady, T0 + 101, 4.0, 1)
    assert steady.P[4, 4] == pytest.approx(p_dk + 20 * FilterConfig().step_constant_sigma_per_step**2)
    # +30 % amplitude = +6.8 % in A^(1/4): sigma 2.0 * 0.5 * 0.068 added to dK
    _walking(f, T0 + 101, 5.2, 1)
    assert f.summary()["step_style_changes"] == 1
    relative = (5.2 / 4.0) ** 0.25 - 1.0
    expected = p_dk + (2.0 * 0.5 * relative) ** 2 + 20 * FilterConfig().step_constant_sigma_per_step**2
    assert f.P[4, 4] == pytest.approx(expected, rel=1e-9)
    _walking(f, T0 + 111, 5.2, 3)  # the new style is the new reference
    assert f.summary()["step_style_changes"] == 1


def test_turn_in_a_segment_adds_position_variance() -> None:
    straight, turning = _started(), _started()
    off = _started(FilterConfig(turn_position_noise_scale=0.0))
    straight.process(Uplink(t0=T0 + 1, segments=(Segment(20, 10.0, 4.0, 0.0),)), FRAME)
    turning.process(Uplink(t0=T0 + 1, segments=(Segment(20, 10.0, 4.0, 15.0),)), FRAME)
    off.process(Uplink(t0=T0 + 1, segments=(Segment(20, 10.0, 4.0, 15.0),)), FRAME)
    length = 20 * 0.5 * 4.0**0.25
    scale = FilterConfig().turn_position_noise_scale
    extra = scale * (math.radians(15.0) * length) ** 2 / 12.0  # b_z estimate 0 at the start
    trace = lambda flt: flt.P[0, 0] + flt.P[1, 1]  # noqa: E731
    assert trace(turning) - trace(off) == pytest.approx(2 * extra, rel=1e-9)
    assert trace(straight) == pytest.approx(trace(off), rel=0.01)  # no turn, no extra noise


def test_a_course_alone_failing_the_gate_is_dropped_and_the_position_used() -> None:
    f = _started()
    out = f.process(
        Uplink(t0=T0 + 1, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(1.0, 0.0, 0.5, 60.0)), FRAME
    )
    outcome = out.fixes[0]
    assert outcome.accepted and outcome.course_rejected and not outcome.reinitialised
    assert outcome.nis > FilterConfig().gate_threshold_3dof
    assert math.degrees(f.x[2]) < 1.0 or math.degrees(f.x[2]) > 359.0  # heading not pulled
    assert f.summary()["courses_rejected"] == 1 and f.summary()["outliers_rejected"] == 0
    # the same disagreement three times in a row: the heading restarts on the course
    for k in range(2):
        f.process(Uplink(t0=T0 + 2 + k, segments=(Segment(0, 1.0, 0.0, 0.0),),
                         fix=_fix_at(1.0, 0.0, 0.5, 60.0)), FRAME)
    assert math.degrees(f.x[2]) == pytest.approx(60.0, abs=1e-6)
    # a 40 m position outlier is still rejected as a whole, course or not
    out = f.process(Uplink(t0=T0 + 5, segments=(Segment(0, 1.0, 0.0, 0.0),),
                           fix=_fix_at(41.0, 0.0, 0.5, 60.0)), FRAME)
    assert not out.fixes[0].accepted and f.summary()["outliers_rejected"] == 1


def test_version_1_checkpoint_still_loads() -> None:
    walk = make_walk(4, n_uplinks=30)
    f = BadgeFilter()
    for u in walk.uplinks[:15]:
        f.process(u, FRAME)
    data = f.to_bytes()
    assert len(data) == 300 and data[0] == 4
    v1 = bytes([1]) + data[1:_CHECKPOINT_V1.size]  # what version 1 wrote: the same prefix
    old = BadgeFilter.from_bytes(v1)
    assert np.array_equal(old.x, f.x) and np.array_equal(old.P, f.P)
    assert old.summary()["steps"] == f.summary()["steps"] and old.summary()["zero_rate_updates"] == 0
    assert old._fs[0, K.FS_AMP_REF] == 0.0  # no reference amplitude yet: the next segment sets it
    for u in walk.uplinks[15:]:
        old.process(u, FRAME)
    assert old.to_bytes()[0] == 4
    with pytest.raises(ValueError, match="version 1 must be 211 bytes"):
        BadgeFilter.from_bytes(v1 + b"\x00")
    with pytest.raises(ValueError, match="empty"):
        BadgeFilter.from_bytes(b"")


def test_version_2_checkpoint_loads_with_nothing_learnt_and_learns_on() -> None:
    walk = make_walk(4, n_uplinks=30)
    f = BadgeFilter()
    for u in walk.uplinks[:15]:
        f.process(u, FRAME)
    data = f.to_bytes()
    assert f._fs[0, K.FS_R_ALPHA] > 0.0  # the fixes so far taught the R scale
    v2 = bytes([2]) + data[1:_CHECKPOINT_V2.size]  # what version 2 wrote: the same prefix
    old = BadgeFilter.from_bytes(v2)
    assert np.array_equal(old.x, f.x) and np.array_equal(old.P, f.P)
    assert old._fs[0, K.FS_R_ALPHA] == 0.0 and old.summary()["hacc_scale"] == 1.0  # the prior
    for u in walk.uplinks[15:]:
        old.process(u, FRAME)
    assert old.to_bytes()[0] == 4 and old._fs[0, K.FS_R_ALPHA] > 0.0
    with pytest.raises(ValueError, match="version 2 must be 236 bytes"):
        BadgeFilter.from_bytes(v2[:-1])


def _slots(f: BadgeFilter) -> np.ndarray:
    bank = f._fs[0, K.FS_STYLE_BANK:K.FS_STYLE_BANK + K.STYLE_SLOTS * K.STYLE_SLOT_SIZE]
    return bank.reshape(K.STYLE_SLOTS, K.STYLE_SLOT_SIZE)


def test_version_3_checkpoint_loads_with_no_style_remembered_and_remembers_on() -> None:
    walk = make_walk(4, n_uplinks=30)  # many style changes (amplitudes 2-5)
    f = BadgeFilter()
    for u in walk.uplinks[:15]:
        f.process(u, FRAME)
    data = f.to_bytes()
    assert np.count_nonzero(_slots(f)[:, K.SLOT_AMP4]) >= 2
    v3 = bytes([3]) + data[1:_CHECKPOINT_V3.size]  # what version 3 wrote: the same prefix
    old = BadgeFilter.from_bytes(v3)
    assert np.array_equal(old.x, f.x) and np.array_equal(old.P, f.P)
    assert old.summary()["hacc_scale"] == f.summary()["hacc_scale"]  # v3's learnt noise kept
    assert not np.any(_slots(old))
    for u in walk.uplinks[15:]:
        old.process(u, FRAME)
    assert old.to_bytes()[0] == 4 and np.count_nonzero(_slots(old)[:, K.SLOT_AMP4]) >= 1
    with pytest.raises(ValueError, match="version 3 must be 252 bytes"):
        BadgeFilter.from_bytes(v3 + b"\x00")


def _walk_north(f: BadgeFilter, t0: int, amplitude: float, k_true: float, n_uplinks: int,
                start_north_m: float, fix_every: int = 0) -> float:
    """Walk north in 10 s uplinks of 20 steps of the true length k_true * A^(1/4); a fix at the
    true position every ``fix_every`` uplinks (0: none). Returns the true north at the end."""
    north = start_north_m
    for k in range(n_uplinks):
        north += 20 * k_true * amplitude**0.25
        fix = _fix_at(north, 0.0, 10.0) if fix_every and (k + 1) % fix_every == 0 else None
        f.process(Uplink(t0=t0 + 10 * k, segments=(Segment(20, 10.0, amplitude, 0.0),), fix=fix),
                  FRAME)
    return north


def test_a_return_to_a_remembered_style_restores_its_step_constant() -> None:
    # Style A (amplitude 4, true K 0.55) then style B (amplitude 9: +22 % in A^(1/4), true
    # K 0.45), each learnt from fixes, then back to A without a fix.
    def history(config: FilterConfig) -> BadgeFilter:
        f = _started(config)
        north = _walk_north(f, T0 + 1, 4.0, 0.55, 30, 0.0, fix_every=3)
        assert f.summary()["step_constant_k"] == pytest.approx(0.55, abs=0.01)
        _walk_north(f, T0 + 301, 9.0, 0.45, 30, north, fix_every=3)
        assert f.summary()["step_constant_k"] == pytest.approx(0.45, abs=0.01)
        assert f.summary()["step_style_changes"] == 1
        return f

    remembering, forgetting = history(FilterConfig()), history(FilterConfig(style_memory=False))
    stored = _slots(remembering)[0]
    assert stored[K.SLOT_AMP4] == np.float32(4.0**0.25)  # stored at float32 precision
    assert FilterConfig().k_nominal - stored[K.SLOT_DK] == pytest.approx(0.55, abs=0.01)
    for f in (remembering, forgetting):
        _walk_north(f, T0 + 601, 4.0, 0.55, 1, 0.0)
        assert f.summary()["step_style_changes"] == 2
    # Back in A: its K at once, about as certain as when it was left (the measurement of the
    # stored dK on top of B's K opened by the change) ...
    assert remembering.summary()["step_constant_k"] == pytest.approx(0.55, abs=0.01)
    assert remembering.P[4, 4] < 1.1 * stored[K.SLOT_VAR]
    # ... where without the memory the filter keeps B's K, wide open, until the next fix.
    assert forgetting.summary()["step_constant_k"] == pytest.approx(0.45, abs=0.01)
    assert forgetting.P[4, 4] > 10 * stored[K.SLOT_VAR]
    # B was remembered in its turn, and both survive the checkpoint.
    restored = BadgeFilter.from_bytes(remembering.to_bytes())
    assert np.array_equal(_slots(restored), _slots(remembering))
    assert np.count_nonzero(_slots(restored)[:, K.SLOT_AMP4]) == 2


def test_simulated_stops_include_turns_in_place_seen_by_the_gyro() -> None:
    frame = LocalFrame(-27.6, -48.52, 10.0)
    base = Scenario(
        name="stops", duration_s=400.0, start_north_m=0.0, start_east_m=0.0,
        legs=(Walk(100.0, 0.0), Stand(120.0), Walk(100.0, 100.0)),
        fix_schedule=(Phase(math.inf, 240.0),), uplink_schedule=(Phase(math.inf, 30.0),),
    )
    turned = []
    for seed in range(6):
        walk = simulate(base, seed, start_time_s=T0, frame=frame)
        a, b = walk.truth.walking_intervals_s[0][1], walk.truth.walking_intervals_s[1][0]
        true_turn = math.degrees(
            np.interp(b, walk.truth.time_s, np.unwrap(walk.truth.heading_rad))
            - np.interp(a, walk.truth.time_s, np.unwrap(walk.truth.heading_rad))
        )
        raw, duration, t = 0.0, 0.0, 0.0
        for u in walk.uplinks:
            t = float(u.t0)
            for seg in u.segments:
                if seg.steps == 0 and a + 0.5 < t + seg.duration_s and t < b - 0.5:
                    raw += seg.dheading_deg
                    duration += seg.duration_s
                t += seg.duration_s
        rotation = raw - walk.wearer.gyro_bias0_deg_s * duration
        assert rotation == pytest.approx(true_turn, abs=4.0)  # gyro noise and sway at the edges
        turned.append(abs(true_turn) >= 10.0)
    assert 1 <= sum(turned) <= 5  # about half of the stops include a turn
    still = dataclasses.replace(base, stand_turn_probability=0.0, stand_sway_sigma_deg=0.0)
    walk = simulate(still, 0, start_time_s=T0, frame=frame)
    a, b = walk.truth.walking_intervals_s[0][1], walk.truth.walking_intervals_s[1][0]
    heading = np.interp([a, b], walk.truth.time_s, np.unwrap(walk.truth.heading_rad))
    assert heading[1] == pytest.approx(heading[0], abs=1e-12)
