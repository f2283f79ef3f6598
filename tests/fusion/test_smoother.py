"""Fixed-interval RTS smoother over replays of the badge EKF."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion import _kernel as K
from fusion import smoother
from fusion._kernel import radius95
from fusion._pack import pack
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.simulator import SimulatedWalk, shift_scenario, simulate
from fusion.smoother import smooth, smooth_history, smooth_outliers
from fusion.uplink import Fix, Uplink
from tests.fusion._ekf_helpers import FRAME, make_walk


def _errors(points, walk) -> np.ndarray:
    tn, te = walk.truth_at(points.time_s)
    return np.hypot(points.north_m - tn, points.east_m - te)


def _dense_rts(hx: np.ndarray, hp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Textbook RTS with dense numpy matrices, straight from the history rows."""
    n = hx.shape[0]
    upper = np.triu_indices(5)

    def full(row: np.ndarray, offset: int) -> np.ndarray:
        m = np.zeros((5, 5))
        m[upper] = row[offset : offset + 15]
        return m + np.triu(m, 1).T

    def jacobian(row: np.ndarray) -> np.ndarray:
        f = np.eye(5)
        for value, (i, j) in zip(row[K.HP_F : K.HP_F + 7], K.F_ENTRIES, strict=True):
            f[i, j] = value
        return f

    xs = np.empty((n, 5))
    ps = np.empty((n, 5, 5))
    xs[-1] = hx[-1, 5:10]
    ps[-1] = full(hp[-1], K.HP_POST)
    for k in range(n - 2, -1, -1):
        p_k = full(hp[k], K.HP_POST)
        x_k = hx[k, 5:10]
        if hx[k + 1, K.HX_BREAK]:
            xs[k], ps[k] = x_k, p_k
            continue
        p_pred = full(hp[k + 1], K.HP_PRED)
        c = p_k @ jacobian(hp[k + 1]).T @ np.linalg.inv(p_pred)
        dx = xs[k + 1] - hx[k + 1, 0:5]
        dx[2] = (dx[2] + math.pi) % (2 * math.pi) - math.pi
        xs[k] = x_k + c @ dx
        xs[k, 2] %= 2 * math.pi
        ps[k] = p_k + c @ (ps[k + 1] - p_pred) @ c.T
    return xs, ps


@pytest.mark.parametrize("case", ["outliers", "long_gaps"])
def test_backward_pass_equals_dense_textbook_rts(case: str) -> None:
    # Re-initialisations (many multipath fixes) and lost headings (long gaps) cut the chain,
    # which the pass must honour.
    if case == "outliers":
        walk = make_walk(5, n_uplinks=60, fix_every=1, multipath_prob=0.5)
    else:
        walk = make_walk(13, n_uplinks=50, gap_prob=0.1, gap_range_s=(700, 1500))
    points, history = BadgeFilter()._replay_with_history(walk.uplinks, FRAME)
    smoothed = smooth(None, walk.uplinks, FRAME, max_outlier_iterations=0)  # the bare RTS pass
    xs, ps = _dense_rts(history.hx, history.hp)
    np.testing.assert_allclose(smoothed.north_m, xs[:, 0], atol=1e-7)
    np.testing.assert_allclose(smoothed.east_m, xs[:, 1], atol=1e-7)
    dpsi = (smoothed.heading_rad - xs[:, 2] + math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(dpsi)) < 1e-9
    expected_acc = [radius95(p[0, 0], p[0, 1], p[1, 1]) for p in ps]
    np.testing.assert_allclose(smoothed.accuracy_m, expected_acc, rtol=1e-7)
    assert history.hx.shape == (len(points), K.N_HX)
    assert history.hx[1:, K.HX_BREAK].sum() >= 1  # at least one re-initialisation after the start


def test_smoothed_error_is_below_real_time_error() -> None:
    for seed in (1, 2, 3):
        walk = make_walk(seed, n_uplinks=60, fix_every=3)
        real_time = BadgeFilter().process_many(walk.uplinks, FRAME).points
        smoothed = smooth(None, walk.uplinks, FRAME)
        np.testing.assert_array_equal(smoothed.time_s, real_time.time_s)
        e_rt, e_s = _errors(real_time, walk), _errors(smoothed, walk)
        assert np.sqrt(np.mean(e_s**2)) < 0.8 * np.sqrt(np.mean(e_rt**2))
        assert np.percentile(e_s, 95) < np.percentile(e_rt, 95)
        assert np.all(smoothed.accuracy_m <= real_time.accuracy_m + 1e-9)  # never less certain
        assert np.all((smoothed.heading_rad >= 0) & (smoothed.heading_rad < 2 * math.pi))


def test_last_smoothed_point_equals_last_filtered_point() -> None:
    walk = make_walk(4, n_uplinks=30)
    real_time = BadgeFilter().process_many(walk.uplinks, FRAME).points
    smoothed = smooth(None, walk.uplinks, FRAME)
    assert len(smoothed) == len(real_time)
    for name in ("time_s", "north_m", "east_m", "heading_rad", "accuracy_m"):
        assert getattr(smoothed, name)[-1] == getattr(real_time, name)[-1]


def test_jump_at_a_late_correction_is_removed() -> None:
    # Fixes in the first 10 uplinks only, then dead reckoning, then one late fix: the real-time
    # track jumps at that fix; the smoothed one spreads the correction over the stretch.
    walk = make_walk(6, n_uplinks=32, fix_every=1, bias_deg_s=0.8, k_true=0.52)
    uplinks = [
        u if i < 10 or i == len(walk.uplinks) - 2 else dataclasses.replace(u, fix=None)
        for i, u in enumerate(walk.uplinks)
    ]
    real_time = BadgeFilter().process_many(uplinks, FRAME).points
    smoothed = smooth(None, uplinks, FRAME)
    late_fix_time = uplinks[-2].t0 + uplinks[-2].fix.offset_s
    k = int(np.searchsorted(real_time.time_s, late_fix_time))
    window = slice(max(k - 5, 0), k + 5)

    def max_step(points) -> float:
        return float(np.max(np.hypot(np.diff(points.north_m[window]), np.diff(points.east_m[window]))))

    print("max point-to-point displacement around the late fix:", max_step(real_time), max_step(smoothed))
    assert max_step(real_time) > 3.0  # a visible jump (steps are ~0.7 m)
    assert max_step(smoothed) < 0.3 * max_step(real_time)
    assert max_step(smoothed) < 1.5


def test_smoothing_from_a_checkpoint_matches_replay_timestamps() -> None:
    walk = make_walk(8, n_uplinks=40, fix_every=2)
    flt = BadgeFilter()
    flt.process_many(walk.uplinks[:20], FRAME)
    state = flt.to_bytes()
    rest = flt.process_many(walk.uplinks[20:], FRAME).points
    smoothed = smooth(state, walk.uplinks[20:], FRAME)
    np.testing.assert_array_equal(smoothed.time_s, rest.time_s)
    assert smoothed.north_m[-1] == rest.north_m[-1]


def test_smoothing_nothing_or_uninitialised_data() -> None:
    assert len(smooth(None, [], FRAME)) == 0
    walk = make_walk(9, n_uplinks=3)
    no_fixes = [dataclasses.replace(u, fix=None) for u in walk.uplinks]
    assert len(smooth(None, no_fixes, FRAME)) == 0
    single = [Uplink(t0=walk.uplinks[0].t0, segments=walk.uplinks[0].segments[:1], fix=walk.uplinks[0].fix)]
    assert len(smooth(None, single, FRAME)) >= 1


# --- outliers decided in hindsight -------------------------------------------------------------

SIM_FRAME = LocalFrame(-27.6, -48.52, 10.0)
SIM_START_S = 1_765_540_800


def _clean_shift(seed: int) -> SimulatedWalk:
    """The 60-minute shift walk without the simulator's own multipath (the draws are unchanged:
    the outlier test still consumes its random number)."""
    scenario = shift_scenario()
    scenario = dataclasses.replace(scenario, sensors=dataclasses.replace(scenario.sensors, outlier_rate=0.0))
    return simulate(scenario, seed, start_time_s=SIM_START_S, frame=SIM_FRAME)


def _displaced(fix: Fix, north_m: float, east_m: float) -> Fix:
    north, east = SIM_FRAME.ned_of_fix(fix.lat, fix.lon, float(fix.alt_m))
    lat, lon = SIM_FRAME.to_geodetic(np.array([north + north_m]), np.array([east + east_m]))
    return dataclasses.replace(fix, lat=float(lat[0]), lon=float(lon[0]))


def _with_two_late_outliers(walk: SimulatedWalk) -> tuple[list[Uplink], tuple[int, int]]:
    """The walk's uplinks with its first two sparse fixes after 1900 s (240 s apart, each after
    240 s of dead reckoning) moved by 30 m and 42 m in one direction: consecutive multipath."""
    late = [i for i, u in enumerate(walk.uplinks) if u.fix is not None and u.fix_time_s - SIM_START_S > 1900]
    a, b = late[0], late[1]
    uplinks = list(walk.uplinks)
    angle = 1.2
    for index, distance in ((a, 30.0), (b, 42.0)):
        fix = uplinks[index].fix
        assert fix is not None
        moved = _displaced(fix, distance * math.cos(angle), distance * math.sin(angle))
        uplinks[index] = dataclasses.replace(uplinks[index], fix=moved)
    return uplinks, (a, b)


def _sim_errors(points, walk: SimulatedWalk) -> np.ndarray:
    north, east = walk.truth.position_at(points.time_s)
    return np.hypot(points.north_m - north, points.east_m - east)


def test_two_consecutive_late_outliers_are_dropped_in_hindsight() -> None:
    walk = _clean_shift(4)
    uplinks, (a, b) = _with_two_late_outliers(walk)
    # At 1900 s the wearer is back in the step style of the first 15 minutes: the step constant
    # remembered for it keeps the prediction narrow and the real-time gate rejects the first
    # outlier already (NIS ~36), so the masked case does not arise: the second one, after 480 s
    # of dead reckoning, passes the gate and the smoother drops it in hindsight ...
    default = smooth_outliers(None, uplinks, SIM_FRAME, max_outlier_iterations=0)
    outcome = {check.uplink_index: check for check in default.fixes}
    assert not outcome[a].applied and outcome[a].nis > 30.0 and outcome[b].applied
    assert smooth_outliers(None, uplinks, SIM_FRAME).dropped == (b,)
    # ... it does on a style walked for the first time (K open): without the memory.
    first_visit = FilterConfig(style_memory=False)
    plain = smooth_outliers(None, uplinks, SIM_FRAME, first_visit, max_outlier_iterations=0)
    robust = smooth_outliers(None, uplinks, SIM_FRAME, first_visit)
    # The real-time gate took the first outlier (240 s of dead reckoning made its prior wide)
    # and then rejected the second one and the good fix after it: the masked case.
    outcome = {check.uplink_index: check for check in plain.fixes}
    assert outcome[a].applied and not outcome[b].applied
    assert sorted(robust.dropped) == [a, b]
    assert robust.reruns <= 4
    start, end = uplinks[a].fix_time_s - 240.0, uplinks[b].fix_time_s + 240.0

    def window_errors(points) -> np.ndarray:
        inside = (points.time_s >= start) & (points.time_s <= end)
        return _sim_errors(points.take(inside), walk)

    e_plain, e_robust = window_errors(plain.points), window_errors(robust.points)
    print("error around the outliers (mean, max), plain:", e_plain.mean(), e_plain.max(),
          "robust:", e_robust.mean(), e_robust.max())
    assert e_plain.max() > 40.0  # the plain smoother follows the multipath
    assert e_robust.max() < 15.0
    assert e_robust.mean() < 0.25 * e_plain.mean()
    # Over the whole walk too, and the 95 % circles stay honest around the outliers.
    p95_plain = np.percentile(_sim_errors(plain.points, walk), 95)
    assert np.percentile(_sim_errors(robust.points, walk), 95) < 0.5 * p95_plain
    inside = (robust.points.time_s >= start) & (robust.points.time_s <= end)
    assert np.mean(e_robust <= robust.points.accuracy_m[inside]) > 0.9


def test_smoothed_track_is_the_plain_smoothing_of_the_uplinks_without_the_dropped_fixes() -> None:
    # Contract of smooth(): the points (and their timestamps) are those of the replay of the
    # uplinks with the dropped fixes removed (dataclasses.replace(uplink, fix=None)).
    walk = _clean_shift(4)
    uplinks, _ = _with_two_late_outliers(walk)
    robust = smooth_outliers(None, uplinks, SIM_FRAME)
    assert robust.dropped
    cleaned = [dataclasses.replace(u, fix=None) if i in robust.dropped else u for i, u in enumerate(uplinks)]
    expected = smooth(None, cleaned, SIM_FRAME, max_outlier_iterations=0)
    for name in ("time_s", "north_m", "east_m", "heading_rad", "accuracy_m"):
        np.testing.assert_array_equal(getattr(robust.points, name), getattr(expected, name))
    real_time = BadgeFilter().process_many(cleaned, SIM_FRAME).points
    np.testing.assert_array_equal(robust.points.time_s, real_time.time_s)
    assert robust.points.north_m[-1] == real_time.north_m[-1]
    assert [c.dropped for c in robust.fixes].count(True) == len(robust.dropped)


def test_clean_walk_drops_nothing_and_equals_the_plain_rts_exactly() -> None:
    for walk in (_clean_shift(1), _clean_shift(7)):
        robust = smooth_outliers(None, walk.uplinks, SIM_FRAME)
        assert robust.dropped == ()
        assert robust.reruns == 0  # nothing suspicious: no re-run at all
        points, history = BadgeFilter()._replay_with_history(walk.uplinks, SIM_FRAME)
        plain = smooth_history(points, history.hx, history.hp)
        for name in ("time_s", "north_m", "east_m", "heading_rad", "accuracy_m"):
            np.testing.assert_array_equal(getattr(robust.points, name), getattr(plain, name))
        statistics = np.array([c.statistic for c in robust.fixes if c.applied])
        statistics = statistics[~np.isnan(statistics)]
        assert statistics.size > 15 and statistics.max() < 18.42
        assert 1.0 < statistics.mean() < 3.5  # chi-square with 2 dof has mean 2


def test_natural_multipath_pair_of_the_shift_benchmark_is_dropped() -> None:
    # bench/accuracy.py, shift scenario, seed 3: the simulator's own multipath at ~2043 s (24 m)
    # and ~2284 s (46 m) both pass the real-time gate; the good fix at ~2522 s is rejected.
    # With the hacc's scale fixed at its true value (1): with the scale learnt from this walk's
    # 24 dense fixes (0.90) a good fix at 362 s is dropped too (docs/fusion.md, "Known limits").
    walk = simulate(shift_scenario(), 3, start_time_s=SIM_START_S, frame=SIM_FRAME)
    fixed = FilterConfig(adapt_noise=False)
    robust = smooth_outliers(None, walk.uplinks, SIM_FRAME, fixed)
    truth = {round(f.time_s): f.outlier for f in walk.fixes if not f.failed}
    dropped_times = sorted(round(walk.uplinks[i].fix_time_s - SIM_START_S) for i in robust.dropped)
    assert dropped_times == [2043, 2284]
    assert all(truth[round(walk.uplinks[i].fix_time_s)] for i in robust.dropped)
    plain = smooth(None, walk.uplinks, SIM_FRAME, fixed, max_outlier_iterations=0)
    assert np.percentile(_sim_errors(plain, walk), 95) > 30.0
    assert np.percentile(_sim_errors(robust.points, walk), 95) < 10.0


def test_hindsight_outlier_decisions_are_deterministic() -> None:
    walk = _clean_shift(4)
    uplinks, _ = _with_two_late_outliers(walk)
    first = smooth_outliers(None, uplinks, SIM_FRAME)
    second = smooth_outliers(None, list(uplinks), SIM_FRAME)
    assert first.dropped == second.dropped and first.reruns == second.reruns
    for name in ("time_s", "north_m", "east_m", "heading_rad", "accuracy_m"):
        assert getattr(first.points, name).tobytes() == getattr(second.points, name).tobytes()
    for x, y in zip(first.fixes, second.fixes, strict=True):
        assert x.applied == y.applied and x.dropped == y.dropped
        assert np.array([x.statistic]).tobytes() == np.array([y.statistic]).tobytes()  # NaN too


def test_hindsight_statistic_is_the_deletion_residual_statistic() -> None:
    # de Jong (1989): for fixed decisions, e^T (R - H P^s H^T)^-1 e of an applied fix equals the
    # statistic of that fix against the smoothing of all the other data, d^T (R + H P^s_(-k)
    # H^T)^-1 d (the replay without it). Exact in a linear model; the EKF relinearises around a
    # slightly different track without the fix: in the 5 s phase (heading still being learnt
    # right after initialisation) within 10 %, over 240 s of dead reckoning a few tenths. With
    # the hacc's scale fixed: a learnt one is another decision that a deletion changes; so is the
    # step constant remembered per style (a function of the earlier fixes), off here too.
    walk = _clean_shift(2)
    fixed = FilterConfig(adapt_noise=False, style_memory=False)
    packed = pack([walk.uplinks], [SIM_FRAME], fixed)
    fixes = smoother._packed_fixes(packed)
    replay = smoother._replay(None, fixed, packed, fixes, [])
    closed, closed_m = smoother._hindsight_statistics(replay, fixes)
    applied = smoother._applied(replay.status)
    compared = 0
    for i in np.flatnonzero(applied & ~np.isnan(closed)).tolist():
        without = smoother._replay(None, fixed, packed, fixes, [i])
        if not np.array_equal(np.delete(without.status, i), np.delete(replay.status, i)):
            continue  # another gate decision changed (or the next fix initialises): another model
        deleted, deleted_m = smoother._hindsight_statistics(without, fixes)
        if fixes.time_s[i] - SIM_START_S <= 120.0:
            assert deleted[i] == pytest.approx(closed[i], rel=0.1, abs=0.05)
            assert deleted_m[i] == pytest.approx(closed_m[i], rel=0.1, abs=0.05)
        else:
            assert abs(deleted[i] - closed[i]) < 0.6
            assert abs(deleted_m[i] - closed_m[i]) < 1.6
        compared += 1
    assert compared > 30


def test_hindsight_test_uses_the_scale_learnt_by_the_end_of_the_stretch() -> None:
    # A receiver at 0.6 x its hacc: the first fixes are applied with the prior scale 1, the
    # end of the walk knows better. The test's R is every fix's hacc^2 times the end scale
    # (what the real-time filter reports after the walk); with R = the applied R the statistic
    # is the plain e^T C^-1 e of the smoothed disturbance.
    scenario = shift_scenario()
    scenario = dataclasses.replace(
        scenario, sensors=dataclasses.replace(scenario.sensors, outlier_rate=0.0, gnss_sigma_scale=0.6))
    walk = simulate(scenario, 2, start_time_s=SIM_START_S, frame=SIM_FRAME)
    config = FilterConfig()
    flt = BadgeFilter(config)
    flt.process_many(walk.uplinks, SIM_FRAME)
    end_scale = float(flt.summary()["hacc_scale"]) ** 2  # type: ignore[arg-type]
    assert end_scale < 0.8
    packed = pack([walk.uplinks], [SIM_FRAME], config)
    fixes = smoother._packed_fixes(packed)
    replay = smoother._replay(None, config, packed, fixes, [])
    np.testing.assert_allclose(replay.r_test_m2, fixes.r_m2 * end_scale, rtol=1e-12)
    applied = smoother._applied(replay.status)
    assert replay.r_m2[applied][0] == pytest.approx(fixes.r_m2[applied][0])  # the prior, 1
    at_end, _ = smoother._hindsight_statistics(replay, fixes)
    as_applied = dataclasses.replace(replay, r_test_m2=replay.r_m2)
    plain, plain_m = smoother._hindsight_statistics(as_applied, fixes)
    k = np.searchsorted(replay.time_s, fixes.time_s, side="right") - 1
    for i in np.flatnonzero(applied & ~np.isnan(plain)).tolist():
        e = fixes.ne_m[i] - replay.xs[k[i], :2]
        nn, ne, ee = replay.ps_pos[k[i], :3]
        c = replay.r_m2[i] * np.eye(2) - np.array([[nn, ne], [ne, ee]])
        assert plain[i] == pytest.approx(float(e @ np.linalg.solve(c, e)), rel=1e-9)
        assert plain_m[i] == pytest.approx(float(np.hypot(*(replay.r_m2[i] * np.linalg.solve(c, e)))), rel=1e-9)
    first = int(np.flatnonzero(applied & ~np.isnan(plain))[0])
    assert at_end[first] > plain[first]  # judged with the smaller variance the walk learnt


def test_outlier_options_are_validated() -> None:
    walk = make_walk(4, n_uplinks=5)
    with pytest.raises(ValueError):
        smooth(None, walk.uplinks, FRAME, outlier_probability=1.0)
    with pytest.raises(ValueError):
        smooth(None, walk.uplinks, FRAME, max_outlier_iterations=-1)


def test_a_sparse_multipath_fix_after_dead_reckoning_is_dropped_and_the_next_one_rejected() -> None:
    # Shift seed 3 on the `high` profile (bench/accuracy.py's worst smoothed walk): a 28.7 m
    # multipath fix at 2043 s passes the gate after 240 s of dead reckoning and a 72 m one at
    # 2284 s is rejected. Until the per-stand zero-rate update (docs/fusion.md) deleting the
    # first let the second in, the cascade the rule "judged on all the fixes" exists for; with
    # the stands now calibrating the gyro the gate rejects the second either way, and the first
    # fails its own deletion test. (No walk of shift / fleet seeds 0-59 exercises the cascade
    # rule any more: the injected pair of the next test does.)
    from fusion.simulator.profiles import sensor_profile

    sensors = sensor_profile("high", 3)
    scenario = dataclasses.replace(shift_scenario(), sensors=sensors)
    walk = simulate(scenario, 3, start_time_s=SIM_START_S, frame=SIM_FRAME)
    # The learnt scale alone (1.26 for a true 1.45): with the evidence against the prior
    # weighing it (docs/fusion.md, "Evidence that the prior is wrong"; 0.67 here) the scale in use
    # is 1.17, and the hindsight test also drops the good fixes of 2762 s and 3001 s ("Known
    # limits"). This test is about the multipath pair, not the scale.
    config = FilterConfig(noise_model_averaging=False)
    result = smooth_outliers(None, walk.uplinks, SIM_FRAME, config)
    outliers = {round(f.time_s - SIM_START_S) for f in walk.fixes if f.outlier and not f.failed}
    dropped_s = {round(walk.uplinks[u].fix_time_s - SIM_START_S) for u in result.dropped}
    assert dropped_s == {2043} and dropped_s <= outliers and 2284 in outliers
    averaged = smooth_outliers(None, walk.uplinks, SIM_FRAME, FilterConfig())
    assert {round(walk.uplinks[u].fix_time_s - SIM_START_S) for u in averaged.dropped} == {
        2043, 2762, 3001}
    packed = pack([walk.uplinks], [SIM_FRAME], config)
    fixes = smoother._packed_fixes(packed)
    first = int(np.flatnonzero(np.round(fixes.time_s - SIM_START_S) == 2043)[0])
    second = int(np.flatnonzero(np.round(fixes.time_s - SIM_START_S) == 2284)[0])
    assert smoother._sparse(fixes, first)
    rerun = smoother._replay(None, config, packed, fixes, [first])
    own, _ = smoother._hindsight_statistics(rerun, fixes)
    assert own[first] > smoother._chi2_2dof_quantile(smoother.OUTLIER_PROBABILITY)
    before = smoother._replay(None, config, packed, fixes, [])
    assert before.status[second] == rerun.status[second] == K.FIX_REJECTED
    tn, te = walk.truth.position_at(result.points.time_s)
    error = np.hypot(result.points.north_m - tn, result.points.east_m - te)
    assert np.percentile(error, 95) < 15.0  # 22.0 m with the multipath fix kept


def test_a_sparse_outlier_whose_deletion_lets_the_next_one_in_is_judged_on_all_fixes() -> None:
    # The cascade rule (docs/fusion.md, "A deletion that cascades") on an injected pair: on the
    # clean shift walk, 35 m of multipath at the sparse fix of ~1084 s passes the gate after
    # 240 s of dead reckoning and pulls the track; 50 m of multipath at the next sparse fix
    # (~1323 s, another direction) is rejected against it. Deleting the first lets the second
    # in (480 s of dead reckoning), which pulls the re-run's track towards the first one's
    # side of the truth, so against that track the first passes its own deletion test: the
    # plain test keeps it. Judged on all the fixes, "the first an outlier" explains them better;
    # the second is then dropped in turn. (The real-time filter withdraws the first itself at the
    # rejected second, docs/fusion.md "Withdrawing an accepted fix": tested without that.)
    walk = _clean_shift(0)
    sparse = [i for i, u in enumerate(walk.uplinks)
              if u.fix is not None and 1000.0 < u.fix_time_s - SIM_START_S < 1400.0]
    a, b = sparse[0], sparse[1]
    uplinks = list(walk.uplinks)
    for index, north_m, east_m in ((a, 35.0, 0.0), (b, 0.0, 50.0)):
        u = uplinks[index]
        assert u.fix is not None and u.fix_time_s is not None
        true_n, true_e = walk.truth.position_at(np.array([u.fix_time_s]))
        lat, lon = SIM_FRAME.to_geodetic(true_n + north_m, true_e + east_m)
        uplinks[index] = dataclasses.replace(u, fix=dataclasses.replace(u.fix, lat=float(lat[0]), lon=float(lon[0])))
    config = FilterConfig(withdraw_min_gap_s=0.0)
    packed = pack([uplinks], [SIM_FRAME], config)
    fixes = smoother._packed_fixes(packed)
    first = int(np.flatnonzero(fixes.uplink == a)[0])
    second = int(np.flatnonzero(fixes.uplink == b)[0])
    assert smoother._sparse(fixes, first)
    threshold = smoother._chi2_2dof_quantile(smoother.OUTLIER_PROBABILITY)
    replay = smoother._replay(None, config, packed, fixes, [])
    statistic, _ = smoother._hindsight_statistics(replay, fixes)
    assert replay.status[first] == K.FIX_ACCEPTED and replay.status[second] == K.FIX_REJECTED
    rerun = smoother._replay(None, config, packed, fixes, [first])
    rerun_statistic, _ = smoother._hindsight_statistics(rerun, fixes)
    assert rerun.status[second] == K.FIX_ACCEPTED  # the deletion cascades
    assert rerun_statistic[first] <= threshold  # the plain deletion test would keep it
    assert smoother._cascade_favours_deletion(replay, statistic, rerun, rerun_statistic, first, threshold)
    result = smooth_outliers(None, uplinks, SIM_FRAME, config)
    assert sorted(result.dropped) == [a, b]
    plain = smooth_outliers(None, uplinks, SIM_FRAME, config, max_outlier_iterations=0)
    p95_plain = np.percentile(_sim_errors(plain.points, walk), 95)
    assert np.percentile(_sim_errors(result.points, walk), 95) < 0.5 * p95_plain


def test_an_applied_fix_before_a_gate_rejected_fix_that_its_hindsight_test_doubts_is_tested() -> None:
    # Shift seed 118 on the `high` profile (a held-out walk of bench/accuracy.py, seeds 60-119):
    # 39 m of multipath at ~1323 s passes the gate after 240 s of dead reckoning (NIS 7.9) and
    # the good fix at ~1565 s is then rejected (NIS 20.1). In hindsight the rejected fix is
    # doubtful (beyond chi-square(2) 0.95) but not beyond the outlier threshold: it is judged
    # against a track the multipath pulled. The pair disagrees, so the applied one is the
    # candidate, and its deletion (which lets the good fix in: a cascade) is judged on all fixes.
    # (The real-time filter now withdraws that fix itself at the rejected one, docs/fusion.md
    # "Withdrawing an accepted fix"; the smoother's rule is tested without that.)
    from fusion.simulator.profiles import sensor_profile

    scenario = dataclasses.replace(shift_scenario(), sensors=sensor_profile("high", 118))
    walk = simulate(scenario, 118, start_time_s=SIM_START_S, frame=SIM_FRAME)
    # (the learnt scale alone: weighed by the evidence against the prior, the scale in use is
    # lower and the good fix's statistic crosses the threshold, 18.9, so the pair is not the
    # near-threshold case this test is about)
    config = FilterConfig(withdraw_min_gap_s=0.0, noise_model_averaging=False)
    plain = smooth_outliers(None, walk.uplinks, SIM_FRAME, config, max_outlier_iterations=0)
    by_time = {round(walk.uplinks[c.uplink_index].fix_time_s - SIM_START_S): c for c in plain.fixes}
    multipath, good = by_time[1323], by_time[1565]
    threshold = smoother._chi2_2dof_quantile(smoother.OUTLIER_PROBABILITY)
    suspect = smoother._chi2_2dof_quantile(smoother.SUSPECT_PROBABILITY)
    assert multipath.applied and suspect < multipath.statistic < threshold
    assert not good.applied and suspect < good.statistic < threshold
    outliers = {round(f.time_s - SIM_START_S) for f in walk.fixes if f.outlier and not f.failed}
    assert 1323 in outliers and 1565 not in outliers
    robust = smooth_outliers(None, walk.uplinks, SIM_FRAME, config)
    dropped_s = {round(walk.uplinks[u].fix_time_s - SIM_START_S) for u in robust.dropped}
    assert dropped_s == {1323}
    assert {round(walk.uplinks[c.uplink_index].fix_time_s - SIM_START_S)
            for c in robust.fixes if c.applied} >= {1565}
    # smoothed p95 28.3 m with the multipath kept; the oracle-tuned filter's is 8.1 m
    assert np.percentile(_sim_errors(robust.points, walk), 95) < 10.0
    assert np.percentile(_sim_errors(plain.points, walk), 95) > 20.0
    # With the default config the real-time filter withdraws it at the good fix, and the smoother
    # replays without it.
    default = smooth_outliers(None, walk.uplinks, SIM_FRAME)
    assert {round(walk.uplinks[u].fix_time_s - SIM_START_S) for u in default.dropped} == {1323}
    assert np.percentile(_sim_errors(default.points, walk), 95) < 10.0
