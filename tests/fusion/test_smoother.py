"""Fixed-interval RTS smoother over replays of the badge EKF."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion import _kernel as K
from fusion._kernel import radius95
from fusion.ekf import BadgeFilter
from fusion.smoother import smooth
from fusion.uplink import Uplink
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
    smoothed = smooth(None, walk.uplinks, FRAME)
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
