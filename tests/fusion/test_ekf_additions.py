"""Model additions beyond FUSION.md (docs/fusion.md, "Model additions"): ZARU, step-style
change and the step constant remembered per style, turn-induced position noise, course dropped
at the gate, older checkpoint versions."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest

from fusion import _kernel as K
from fusion.config import FilterConfig
from fusion.ekf import _COPY_HEAD, _LAYOUTS, BadgeFilter, _log_odds_of
from fusion.geodesy import LocalFrame
from fusion.simulator import Phase, Scenario, Stand, Walk, simulate
from fusion.uplink import Fix, Segment, Uplink
from tests.fusion._ekf_helpers import FRAME, make_walk

T0 = 1_760_000_000
# the main block of each version (fusion.ekf._LAYOUTS; the frozen checkpoints of every version,
# as the code of its time wrote them: tests/fusion/test_checkpoint_versions.py)
_CHECKPOINT_V1, _CHECKPOINT_V2, _CHECKPOINT_V3, _CHECKPOINT_V4, _CHECKPOINT_V5, _CHECKPOINT_V7, _CHECKPOINT = (
    _LAYOUTS[v].struct for v in (1, 2, 3, 4, 5, 7, 9))


def _fix_at(north: float, east: float, offset_s: float = 0.0, course_deg: float | None = 0.0) -> Fix:
    lat, lon = FRAME.to_geodetic(north, east)
    return Fix(offset_s, lat, lon, int(FRAME.alt0_m), 3.0, course_deg, None if course_deg is None else 4)


def _started(config: FilterConfig | None = None) -> BadgeFilter:
    f = BadgeFilter(config)
    f.process(Uplink(t0=T0, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(0, 0)), FRAME)
    return f


def _stand(f: BadgeFilter, t0: int, seconds: int, per_uplink_s: int, rate_deg_s: float) -> int:
    """Standing from t0 for ``seconds`` in uplinks of ``per_uplink_s`` (raw gyro = rate * D);
    returns the time it ends."""
    for t in range(t0, t0 + seconds, per_uplink_s):
        segment = Segment(0, float(per_uplink_s), 0.0, rate_deg_s * per_uplink_s)
        f.process(Uplink(t0=t, segments=(segment,)), FRAME)
    return t0 + seconds


def _walk_on(f: BadgeFilter, t0: int, rate_deg_s: float) -> None:
    """Ten steps in 5 s, straight (the raw gyro sees only the bias)."""
    f.process(Uplink(t0=t0, segments=(Segment(10, 5.0, 3.0, rate_deg_s * 5.0),)), FRAME)


def test_zero_rate_update_takes_the_whole_stand_when_the_wearer_walks_again() -> None:
    bias_deg_s = 0.5
    f = _started()
    heading_before = math.degrees(f.x[2])
    end = _stand(f, T0 + 1, 180, 30, bias_deg_s)
    # the stand goes on over seven uplinks: no update yet, its integral and duration are kept
    assert f.summary()["zero_rate_updates"] == 0
    assert f._fs[0, K.FS_STAND_S] == 181.0  # with the starting uplink's second
    _walk_on(f, end, bias_deg_s)
    s = f.summary()
    assert s["zero_rate_updates"] == 1 and s["zero_rate_rejected"] == 0
    assert f._fs[0, K.FS_STAND_S] == 0.0
    # prior sigma 1 deg/s; one 180 s stand with a 3 deg body-rotation sigma: ~0.017 deg/s
    assert s["gyro_bias_deg_s"] == pytest.approx(bias_deg_s, abs=0.03)
    assert s["gyro_bias_sigma_deg_s"] < 0.03
    # the heading follows through the psi-b_z cross-covariance: no drift from the bias
    assert abs(((math.degrees(f.x[2]) - heading_before + 180) % 360) - 180) < 2.0
    # switched off: no update at all
    g = _started(FilterConfig(zero_rate_update=False))
    _walk_on(g, _stand(g, T0 + 1, 30, 30, 0.5), 0.5)
    assert g.summary()["zero_rate_updates"] == 0 and g.x[3] == 0.0


def test_a_stand_in_one_second_uplinks_measures_the_bias_as_one_long_segment() -> None:
    """The 1 Hz phase: a 100 s stand arrives as 100 segments of 1 s. The body's sway does not
    accumulate, so they carry what one 100 s segment does (fleet seed 79, docs/fusion.md)."""
    bias_deg_s = -0.25
    results = []
    for per_uplink_s in (1, 100):
        f = _started()
        _walk_on(f, _stand(f, T0 + 1, 100, per_uplink_s, bias_deg_s), bias_deg_s)
        assert f.summary()["zero_rate_updates"] == 1
        results.append((f.x[3], f.P[3, 3], f.x[2]))
    (b1, v1, psi1), (b100, v100, psi100) = results
    assert math.degrees(b1) == pytest.approx(bias_deg_s, abs=0.05)
    assert b1 == pytest.approx(b100, abs=1e-9) and v1 == pytest.approx(v100, rel=1e-6)
    assert psi1 == pytest.approx(psi100, abs=1e-4)  # the per-second heading noise, differently cut


def test_a_turn_in_place_ends_the_stand_and_the_gate_rejects_a_slow_one() -> None:
    bias_deg_s = 0.5
    f = _started()
    heading = math.degrees(f.x[2])  # the stand's update undoes the drift at the prior bias
    end = _stand(f, T0 + 1, 300, 30, bias_deg_s)
    # A segment that fails the gate alone is a turn, not standing: the stand before it is
    # applied there and the turn is no part of it (the heading turns with it).
    f.process(Uplink(t0=end, segments=(Segment(0, 2.0, 0.0, 40.0 + bias_deg_s * 2.0),)), FRAME)
    s = f.summary()
    assert s["zero_rate_updates"] == 1 and s["zero_rate_rejected"] == 1
    assert f._fs[0, K.FS_STAND_S] == 0.0
    assert s["gyro_bias_deg_s"] == pytest.approx(bias_deg_s, abs=0.02)
    assert math.degrees(f.x[2]) == pytest.approx((heading + 40.0) % 360, abs=3.0)
    # A slow turn within a stand (12 deg over 3 segments, each passing alone) is no zero rate:
    # the gate rejects the whole stand, and the state is unchanged.
    end = _stand(f, end + 2, 60, 30, bias_deg_s)
    for k in range(3):
        segment = Segment(0, 10.0, 0.0, 4.0 + bias_deg_s * 10.0)
        f.process(Uplink(t0=end + 10 * k, segments=(segment,)), FRAME)
    assert f.summary()["zero_rate_rejected"] == 1 and f._fs[0, K.FS_STAND_S] == 90.0
    bias_before = f.x[3]
    _walk_on(f, end + 30, bias_deg_s)
    assert f.summary()["zero_rate_rejected"] == 2 and f.x[3] == bias_before


def test_short_pauses_between_steps_and_stands_across_a_gap_are_no_zero_rate_measurement() -> None:
    f = _started()
    _walk_on(f, T0 + 1, 0.0)  # walking: the starting uplink's second (a 1 s stand) is skipped
    pause = (Segment(0, 1.5, 0.0, 2.0), Segment(10, 5.0, 3.0, 0.0))
    f.process(Uplink(t0=T0 + 6, segments=pause), FRAME)
    assert f.summary()["zero_rate_updates"] == 0 and f.summary()["zero_rate_rejected"] == 0
    # the uplinks of a stand are lost: what the gyro saw then is unknown, the stand restarts
    _stand(f, T0 + 13, 30, 30, 0.5)
    _walk_on(f, T0 + 13 + 30 + 60, 0.5)
    assert f.summary()["zero_rate_updates"] == 0 and f.summary()["gaps"] == 1


def test_a_stand_in_progress_survives_a_checkpoint() -> None:
    f = _started()
    _stand(f, T0 + 1, 60, 30, 0.5)
    restored = BadgeFilter.from_bytes(f.to_bytes())
    for g in (f, restored):
        _walk_on(g, T0 + 61, 0.5)
        assert g.summary()["zero_rate_updates"] == 1
    assert np.array_equal(f.x, restored.x) and np.array_equal(f.P, restored.P)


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
    assert len(data) >= 338 and data[0] == 9
    v1 = bytes([1]) + data[1:_CHECKPOINT_V1.size]  # what version 1 wrote: the same prefix
    old = BadgeFilter.from_bytes(v1)
    assert np.array_equal(old.x, f.x) and np.array_equal(old.P, f.P)
    assert old.summary()["steps"] == f.summary()["steps"] and old.summary()["zero_rate_updates"] == 0
    assert old._fs[0, K.FS_AMP_REF] == 0.0  # no reference amplitude yet: the next segment sets it
    for u in walk.uplinks[15:]:
        old.process(u, FRAME)
    assert old.to_bytes()[0] == 9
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
    assert old.to_bytes()[0] == 9 and old._fs[0, K.FS_R_ALPHA] > 0.0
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
    assert old.summary()["hacc_scale_learnt"] == f.summary()["hacc_scale_learnt"]  # v3 learnt noise kept
    assert not np.any(_slots(old))
    for u in walk.uplinks[15:]:
        old.process(u, FRAME)
    assert old.to_bytes()[0] == 9 and np.count_nonzero(_slots(old)[:, K.SLOT_AMP4]) >= 1
    with pytest.raises(ValueError, match="version 3 must be 252 bytes"):
        BadgeFilter.from_bytes(v3 + b"\x00")


def test_version_4_checkpoint_loads_with_no_stand_in_progress() -> None:
    f = _started()
    _stand(f, T0 + 1, 60, 30, 0.5)
    data = f.to_bytes()
    v4 = bytes([4]) + data[1:_CHECKPOINT_V4.size]  # what version 4 wrote: the same prefix
    old = BadgeFilter.from_bytes(v4)
    assert np.array_equal(old.x, f.x) and np.array_equal(old.P, f.P)
    assert old._fs[0, K.FS_STAND_S] == 0.0 and f._fs[0, K.FS_STAND_S] == 61.0
    _walk_on(old, T0 + 61, 0.5)
    assert old.summary()["zero_rate_updates"] == 0 and old.to_bytes()[0] == 9
    with pytest.raises(ValueError, match="version 4 must be 300 bytes"):
        BadgeFilter.from_bytes(v4 + b"\x00")


def _after_a_sparse_fix(config: FilterConfig | None = None) -> tuple[BadgeFilter, list[Uplink]]:
    """A filter right after an accepted sparse fix (carrying a copy without it), and the rest
    of the walk."""
    walk = make_walk(21, n_uplinks=40, fix_every=3)
    f = BadgeFilter(config)
    for n, u in enumerate(walk.uplinks):
        f.process(u, FRAME)
        if n > 10 and f._fs[0, K.FS_SH_ACTIVE] != 0.0:
            return f, walk.uplinks[n + 1:]
    raise AssertionError("no sparse fix accepted")


def test_version_5_checkpoint_loads_with_no_copy_and_no_last_fix() -> None:
    f, rest = _after_a_sparse_fix()
    data = f.to_bytes()
    assert len(data) > 338 and data[0] == 9  # the copy goes with the checkpoint
    v5 = bytes([5]) + data[1:_CHECKPOINT_V5.size]  # what version 5 wrote: the same prefix
    old = BadgeFilter.from_bytes(v5)
    assert np.array_equal(old.x, f.x) and np.array_equal(old.P, f.P)
    assert old._fs[0, K.FS_SH_ACTIVE] == 0.0 and old._fs[0, K.FS_LAST_FIX_T] == 0.0
    for u in rest:
        old.process(u, FRAME)
    assert old.to_bytes()[0] == 9
    with pytest.raises(ValueError, match="version 5 must be 316 bytes"):
        BadgeFilter.from_bytes(v5 + b"\x00")


def test_a_checkpoint_carrying_a_copy_restores_it_bit_exactly() -> None:
    f, rest = _after_a_sparse_fix()
    data = f.to_bytes()
    restored = BadgeFilter.from_bytes(data)
    assert restored.to_bytes() == data
    np.testing.assert_array_equal(restored._fs, f._fs)
    np.testing.assert_array_equal(restored._is, f._is)
    for u in rest:
        a, b = restored.process(u, FRAME), f.process(u, FRAME)
        assert a.fixes == b.fixes
        for name in ("time_s", "north_m", "east_m", "heading_rad", "accuracy_m"):
            np.testing.assert_array_equal(getattr(a.points, name), getattr(b.points, name))
    assert restored.to_bytes() == f.to_bytes()
    with pytest.raises(ValueError, match="with a copy must be at least 530 bytes"):
        BadgeFilter.from_bytes(data[:338])
    for wrong in (data[:-1], data + bytes(8)):
        with pytest.raises(ValueError, match="its copy must be"):
            BadgeFilter.from_bytes(wrong)
    with pytest.raises(ValueError, match="a copy of 191 bytes"):
        BadgeFilter.from_bytes(data[:529])
    bad_mask = bytearray(data)
    bad_mask[338 + 23 * 8 + 7] |= 0x80  # bit 63: no such entry
    with pytest.raises(ValueError, match="copy mask"):
        BadgeFilter.from_bytes(bytes(bad_mask))


def test_the_copy_is_stored_as_its_difference_from_the_filter() -> None:
    """Version 8 on stores of the copy's float and integer state only the entries that differ
    from the filter's: here the learnt noise, its evidence and the fix counters (the copy did not
    see the fix), a few of 38 entries."""
    f, _ = _after_a_sparse_fix()
    data = f.to_bytes()
    fs = f._fs[0]
    differ_fs = np.flatnonzero(fs[K.FS_SH_FS:K.FS_SH_FS + K.N_FS_FILTER] != fs[:K.N_FS_FILTER]).tolist()
    differ_is = np.flatnonzero(fs[K.FS_SH_IS:K.FS_SH_IS + K.N_IS] != f._is[0]).tolist()
    assert {K.FS_R_ALPHA, K.FS_R_BETA} <= set(differ_fs) and {K.IS_FIXES_USED, K.IS_FIXES_SEEN} <= set(differ_is)
    assert len(data) == 338 + 24 + 40 + 120 + 8 + 8 * (len(differ_fs) + len(differ_is)) < 338 + 8 * (23 + 20 + 18)
    # bit for bit: a -0.0 where the filter has 0.0 is stored
    g = BadgeFilter.from_bytes(data)
    g._fs[0, K.FS_SH_FS + K.FS_STAND_DPSI] = -0.0
    assert g._fs[0, K.FS_STAND_DPSI] == 0.0
    h = BadgeFilter.from_bytes(g.to_bytes())
    assert len(g.to_bytes()) == len(data) + 8 and np.signbit(h._fs[0, K.FS_SH_FS + K.FS_STAND_DPSI])
    # a consecutive count the main block saturates (u8) is the copy's own where they differ
    g._is[0, K.IS_CONSECUTIVE] = 300
    g._fs[0, K.FS_SH_IS + K.IS_CONSECUTIVE] = 300.0
    h = BadgeFilter.from_bytes(g.to_bytes())
    assert h._is[0, K.IS_CONSECUTIVE] == 255 and h._fs[0, K.FS_SH_IS + K.IS_CONSECUTIVE] == 300.0


def _as_version_7(f: BadgeFilter) -> bytes:
    """What version 7 wrote for the state of ``f``: no withdrawn-fix count (the main block's
    last u32), the copy whole, its integer state without its last entry (that count)."""
    fixed = bytes([7]) + f.to_bytes()[1:_CHECKPOINT_V7.size]
    fs = f._fs[0]
    if not fs[K.FS_SH_ACTIVE]:
        return fixed
    copy_p = fs[K.FS_SH_P:K.FS_SH_P + 25].reshape(5, 5)
    copy = _LAYOUTS[7].copy
    assert copy is not None
    return fixed + copy.pack(
        *fs[K.FS_SH_COST_KEEP:K.FS_SH_X + 5].tolist(), *copy_p[np.triu_indices(5)].tolist(),
        *fs[K.FS_SH_FS:K.FS_SH_FS + _LAYOUTS[7].copy_fs].tolist(),  # no log odds
        *(int(v) for v in fs[K.FS_SH_IS:K.FS_SH_IS + 17]))


def _as_version_8(f: BadgeFilter) -> bytes:
    """What version 8 wrote for the state of ``f``: no log odds (the main block's last double;
    the copy's float state 19 entries), the copy as its difference from the filter."""
    v8 = _LAYOUTS[8]
    fixed = bytes([8]) + f.to_bytes()[1:v8.struct.size]
    fs = f._fs[0]
    if not fs[K.FS_SH_ACTIVE]:
        return fixed
    restored = v8.restore(fixed)
    copy_fs = fs[K.FS_SH_FS:K.FS_SH_FS + v8.copy_fs].tolist()
    copy_is = [int(v) for v in fs[K.FS_SH_IS:K.FS_SH_IS + v8.copy_is]]
    fs_differs = [i for i, v in enumerate(copy_fs) if v != restored[2][i]]
    is_differs = [i for i, v in enumerate(copy_is) if v != restored[3][i]]
    mask = sum(1 << i for i in fs_differs) | sum(1 << (32 + i) for i in is_differs)
    copy_p = fs[K.FS_SH_P:K.FS_SH_P + 25].reshape(5, 5)
    head = _COPY_HEAD.pack(*fs[K.FS_SH_COST_KEEP:K.FS_SH_X + 5].tolist(),
                           *copy_p[np.triu_indices(5)].tolist(), mask)
    return (fixed + head + struct.pack(f"<{len(fs_differs)}d{len(is_differs)}q",
                                       *(copy_fs[i] for i in fs_differs), *(copy_is[i] for i in is_differs)))


def _as_version_6(f: BadgeFilter) -> bytes:
    """What version 6 wrote for the state of ``f``: no origin flag, the copy's integer state
    without its last entry (the origin flag)."""
    data = _as_version_7(f)
    fixed = bytes([6]) + data[1:_CHECKPOINT_V5.size + 8] + data[_CHECKPOINT_V7.size - 1:_CHECKPOINT_V7.size]
    return fixed + (data[_CHECKPOINT_V7.size:-8] if len(data) > _CHECKPOINT_V7.size else b"")


def test_version_6_checkpoint_loads_with_its_origin_confirmed() -> None:
    f = _started()  # the origin: no fix has confirmed it yet
    data = f.to_bytes()
    assert data[_CHECKPOINT_V7.size - 2] == 1
    old = BadgeFilter.from_bytes(_as_version_6(f))
    assert np.array_equal(old.x, f.x) and np.array_equal(old.P, f.P)
    assert old._is[0, K.IS_ORIGIN_ALONE] == 0 and old.to_bytes()[0] == 9  # a running badge's
    assert BadgeFilter.from_bytes(data).to_bytes() == data
    with pytest.raises(ValueError, match="version 6 must be 325 bytes"):
        BadgeFilter.from_bytes(_as_version_6(f) + b"\x00")
    g, _ = _after_a_sparse_fix()  # with a copy
    g._fs[0, K.FS_SH_IS + K.IS_ORIGIN_ALONE] = 1  # (its copy's origin alone, to see it confirmed)
    old = BadgeFilter.from_bytes(_as_version_6(g))
    # the origin flags (the badge's, its copy's) confirmed; the copy's withdrawn count 0 (the
    # badge's is 0 here too); the rest as it was
    assert old._fs[0, K.FS_SH_ACTIVE] == 1.0 and old._fs[0, K.FS_SH_IS + K.IS_ORIGIN_ALONE] == 0.0
    expected = g._fs[0].copy()
    expected[K.FS_SH_IS + K.IS_ORIGIN_ALONE] = 0.0
    # (the log odds, the badge's and its copy's, from their alpha and beta: version 9's)
    expected[K.FS_R_LOG_ODDS] = _log_odds_of(g._fs[0], g.config)
    expected[K.FS_SH_FS + K.FS_R_LOG_ODDS] = _log_odds_of(g._fs[0, K.FS_SH_FS:], g.config)
    np.testing.assert_array_equal(old._fs[0], expected)
    np.testing.assert_array_equal(old._is[0], g._is[0])
    assert BadgeFilter.from_bytes(_as_version_7(g))._fs[0, K.FS_SH_IS + K.IS_ORIGIN_ALONE] == 1.0


@pytest.mark.parametrize("version", [7, 8])
def test_a_checkpoint_before_version_9_loads_with_the_odds_its_posterior_implies(version: int) -> None:
    # Written with no forgetting, the odds an old checkpoint's alpha and beta imply (the
    # closed-form Bayes factor against the prior) are the odds the kernel keeps fix by fix.
    config = FilterConfig(noise_forgetting=1.0)
    g, rest = _after_a_sparse_fix(config)  # with a copy
    odds = g._fs[0, K.FS_R_LOG_ODDS]
    assert odds != 0.0
    assert _log_odds_of(g._fs[0], config) == pytest.approx(odds, rel=1e-9, abs=1e-12)
    copy_fs = g._fs[0, K.FS_SH_FS:K.FS_SH_FS + K.N_FS_FILTER]
    assert copy_fs[K.FS_R_LOG_ODDS] != odds
    assert _log_odds_of(copy_fs, config) == pytest.approx(copy_fs[K.FS_R_LOG_ODDS], rel=1e-9)
    data = g.to_bytes()
    as_old = _as_version_7 if version == 7 else _as_version_8
    old_data = as_old(g)
    copy7 = _LAYOUTS[7].copy
    assert copy7 is not None
    # version 8: the same but the two log odds (the copy's differs from the filter's: stored)
    assert old_data[0] == version and len(old_data) == (
        _CHECKPOINT_V7.size + copy7.size if version == 7 else len(data) - 16)
    old = BadgeFilter.from_bytes(old_data, config)
    assert old._fs[0, K.FS_R_LOG_ODDS] == pytest.approx(odds, rel=1e-9)
    assert old._fs[0, K.FS_SH_FS + K.FS_R_LOG_ODDS] == pytest.approx(copy_fs[K.FS_R_LOG_ODDS], rel=1e-9)
    assert old.summary()["hacc_scale"] == pytest.approx(g.summary()["hacc_scale"], rel=1e-9)
    assert old.to_bytes()[0] == 9 and len(old.to_bytes()) == len(data)
    # the odds depend on the config (its prior): restored under the one given
    other = FilterConfig(noise_forgetting=1.0, hacc_scale=1.5)
    assert BadgeFilter.from_bytes(old_data, other)._fs[0, K.FS_R_LOG_ODDS] == _log_odds_of(g._fs[0], other) != (
        pytest.approx(odds))
    for u in rest:
        a, b = old.process(u, FRAME), g.process(u, FRAME)
        assert [o.accepted for o in a.fixes] == [o.accepted for o in b.fixes]
    np.testing.assert_allclose(old.x, g.x, rtol=1e-9, atol=1e-9)
    # nothing learnt yet: even odds
    assert BadgeFilter.from_bytes(as_old(BadgeFilter()))._fs[0, K.FS_R_LOG_ODDS] == 0.0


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
