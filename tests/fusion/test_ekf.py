"""Behaviour of the badge EKF on constructed situations (see docs/fusion.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion import _kernel as K
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter, process_batch
from fusion.track import TrackPoints
from fusion.uplink import Fix, Segment, Uplink
from tests.fusion._ekf_helpers import FRAME, make_walk, patrol_with_multipath

T0 = 1_760_000_000


def _fix_at(north: float, east: float, offset_s: float = 0.0, course_deg: float | None = 0.0,
            hacc_m: float = 3.0, cacc_deg: int | None = 4) -> Fix:
    lat, lon = FRAME.to_geodetic(north, east)
    return Fix(offset_s, lat, lon, int(FRAME.alt0_m), hacc_m, course_deg, cacc_deg)


def _started(course_deg: float = 0.0) -> BadgeFilter:
    f = BadgeFilter()
    f.process(Uplink(t0=T0, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(0, 0, 0.0, course_deg)), FRAME)
    assert f.initialised
    return f


def _confirmed() -> BadgeFilter:
    """Started, and its origin confirmed by a second fix (a run of rejections then needs
    ``reinit_after_rejections`` fixes to re-initialise; an unconfirmed origin, one)."""
    f = _started()
    out = f.process(Uplink(t0=T0 + 1, segments=(Segment(0, 1.0, 0.0, 0.0),),
                           fix=_fix_at(0.5, -0.5, 0.5, None)), FRAME)
    assert out.fixes[0].accepted
    return f


# --- Jacobians ---------------------------------------------------------------------------

def _transition(x: np.ndarray, amp4: float, dt: float, omega: float) -> np.ndarray:
    x = x.copy()
    K.predict_step(x, np.eye(5), amp4, dt, omega, True, FilterConfig().kernel_parameters(), False, np.eye(5))
    return x


@pytest.mark.parametrize("psi", [0.3, 1.9, 4.0, 5.5])
def test_step_jacobian_matches_numerical_differentiation(psi: float) -> None:
    x = np.array([12.0, -7.0, psi, math.radians(0.4), 0.03])
    amp4, dt, omega = 3.2**0.25, 0.55, math.radians(8.0)
    facc = np.eye(5)
    K.predict_step(x.copy(), np.eye(5), amp4, dt, omega, True, FilterConfig().kernel_parameters(), True, facc)
    numeric = np.empty((5, 5))
    for j in range(5):
        h = 1e-6
        plus, minus = x.copy(), x.copy()
        plus[j] += h
        minus[j] -= h
        diff = _transition(plus, amp4, dt, omega) - _transition(minus, amp4, dt, omega)
        diff[2] = (diff[2] + math.pi) % (2 * math.pi) - math.pi
        numeric[:, j] = diff / (2 * h)
    np.testing.assert_allclose(facc, numeric, atol=1e-7)
    # the non-trivial entries of FUSION.md
    d = (0.5 - x[4]) * amp4
    assert facc[0, 2] == pytest.approx(-d * math.sin(psi))
    assert facc[1, 4] == pytest.approx(-amp4 * math.sin(psi))
    assert facc[2, 3] == pytest.approx(-dt)


def test_time_only_jacobian_matches_numerical_differentiation() -> None:
    prm = FilterConfig().kernel_parameters()
    x = np.array([1.0, 2.0, 1.0, 0.01, 0.0])
    facc = np.eye(5)
    K.predict_time(x.copy(), np.eye(5), 4.0, 0.02, prm, True, facc)
    numeric = np.empty((5, 5))
    for j in range(5):
        plus, minus = x.copy(), x.copy()
        plus[j] += 1e-6
        minus[j] -= 1e-6
        K.predict_time(plus, np.eye(5), 4.0, 0.02, prm, False, facc.copy())
        K.predict_time(minus, np.eye(5), 4.0, 0.02, prm, False, facc.copy())
        numeric[:, j] = (plus - minus) / 2e-6
    np.testing.assert_allclose(facc, numeric, atol=1e-7)


# --- heading wrap ------------------------------------------------------------------------

def test_heading_wraps_when_walking_north_through_zero() -> None:
    f = _started(course_deg=359.0)
    # 10 steps turning +4 degrees in total: 359 -> 3 degrees (bias still ~0 in the estimate)
    out = f.process(Uplink(t0=T0 + 1, segments=(Segment(10, 5.0, 3.0, 4.0),)), FRAME)
    headings = np.degrees(out.points.heading_rad)
    assert np.all((out.points.heading_rad >= 0) & (out.points.heading_rad < 2 * math.pi))
    assert headings[0] > 359.0 and headings[-1] == pytest.approx(3.0, abs=0.05)
    assert np.all(out.points.north_m[1:] > out.points.north_m[:-1])  # still walking north
    # A course of 1 degree against a state of ~3 degrees: residual -2 degrees, not +358.
    north_now = f.x[0]
    out = f.process(
        Uplink(t0=T0 + 6, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(north_now, f.x[1], 0.5, 1.0)),
        FRAME,
    )
    assert out.fixes[0].accepted and out.fixes[0].nis < 2.0
    heading = math.degrees(f.x[2])
    assert heading < 3.0 and heading > 0.5  # pulled towards 1 degree, across no wrap


def test_course_of_359_against_a_state_of_1_degree() -> None:
    f = _started(course_deg=1.0)
    out = f.process(
        Uplink(t0=T0 + 1, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(0, 0, 0.5, 359.0)), FRAME
    )
    assert out.fixes[0].accepted and out.fixes[0].nis < 1.0
    assert math.degrees(f.x[2]) > 358.0 or math.degrees(f.x[2]) < 1.0


# --- standing still ----------------------------------------------------------------------

def test_stationary_wearer_position_stays_and_covariance_grows_with_time() -> None:
    f = _started()
    x_before = f.x
    p_nn_before = f.P[0, 0]
    accuracies = []
    times = []
    for k in range(20):  # 20 uplinks of 30 s standing (0-step segments)
        out = f.process(Uplink(t0=T0 + 1 + 30 * k, segments=(Segment(0, 30.0, 0.0, 0.0),)), FRAME)
        assert len(out.points) == 1  # one point at the end of each 0-step segment
        accuracies.append(out.points.accuracy_m[0])
        times.append(out.points.time_s[0])
        assert out.points.north_m[0] == x_before[0] and out.points.east_m[0] == x_before[1]
    assert np.all(np.diff(accuracies) > 0)
    assert times == [T0 + 31.0 + 30 * k for k in range(20)]
    # position variance grew by the random walk over 600 s, per axis
    sigma = FilterConfig().position_sigma_m_per_sqrt_s
    assert f.P[0, 0] == pytest.approx(p_nn_before + sigma**2 * 600.0, rel=1e-12)
    assert f.summary()["steps"] == 0


# --- gate and re-initialisation ----------------------------------------------------------

def test_gate_rejects_a_50_m_multipath_fix() -> None:
    f = _started()
    f.process(Uplink(t0=T0 + 1, segments=(Segment(0, 30.0, 0.0, 0.0),), fix=_fix_at(1.0, -1.0, 20.0, None)), FRAME)
    before = f.x
    out = f.process(
        Uplink(t0=T0 + 31, segments=(Segment(0, 30.0, 0.0, 0.0),), fix=_fix_at(35.0, 35.0, 10.0, None, hacc_m=3.0)),
        FRAME,
    )
    assert not out.fixes[0].accepted and not out.fixes[0].reinitialised
    assert out.fixes[0].nis > FilterConfig().gate_threshold_2dof
    np.testing.assert_array_equal(f.x[:2], before[:2])
    assert len(out.points) == 1  # the rejected fix emits no point
    assert f.summary()["outliers_rejected"] == 1


def test_reinitialises_after_three_consecutive_outliers() -> None:
    f = _confirmed()
    outcomes = []
    for k in range(3):
        out = f.process(
            Uplink(t0=T0 + 2 + 10 * k, segments=(Segment(0, 10.0, 0.0, 0.0),),
                   fix=_fix_at(200.0, 100.0, 5.0, 90.0, hacc_m=2.0)),
            FRAME,
        )
        outcomes.extend(out.fixes)
    assert [o.accepted for o in outcomes] == [False, False, False]
    assert [o.reinitialised for o in outcomes] == [False, False, True]
    x = f.x
    n_fix, e_fix = FRAME.to_ned(*FRAME.to_geodetic(200.0, 100.0), FRAME.alt0_m)
    assert x[0] == pytest.approx(n_fix, abs=1e-6) and x[1] == pytest.approx(e_fix, abs=1e-6)
    assert math.degrees(x[2]) == pytest.approx(90.0, abs=0.2)  # heading from the course too
    s = f.summary()
    assert s["outliers_rejected"] == 2 and s["reinitialisations"] == 1
    # After re-initialisation the position covariance is the fix's (its hacc^2 times the R scale
    # the confirming fix taught), decoupled from the rest.
    r_pos = 4.0 * s["hacc_scale"] ** 2
    assert f.P[0, 0] == pytest.approx(r_pos + FilterConfig().position_sigma_m_per_sqrt_s**2 * 5.0)
    # A following consistent fix is accepted again.
    out = f.process(Uplink(t0=T0 + 32, segments=(Segment(0, 5.0, 0.0, 0.0),), fix=_fix_at(201.0, 99.0, 1.0, None)),
                    FRAME)
    assert out.fixes[0].accepted


def test_a_good_fix_between_outliers_resets_the_count() -> None:
    f = _confirmed()
    fixes = [(100.0, 0.0), (100.0, 0.0), (0.5, 0.5), (100.0, 0.0), (100.0, 0.0)]
    for k, (n, e) in enumerate(fixes):
        f.process(Uplink(t0=T0 + 2 + 5 * k, segments=(Segment(0, 5.0, 0.0, 0.0),), fix=_fix_at(n, e, 1.0, None)), FRAME)
    s = f.summary()
    assert s["reinitialisations"] == 0 and s["outliers_rejected"] == 4


def test_a_fix_rejecting_an_unconfirmed_origin_replaces_it() -> None:
    # The origin is one fix; a fix that rejects it is one against one and replaces it. The fix
    # that agrees with the new origin confirms it, and then outliers need three in a row.
    f = _started()
    fixes = [(60.0, 0.0), (60.5, 0.5), (0.0, 0.0), (0.0, 0.0)]
    outcomes = []
    for k, (n, e) in enumerate(fixes):
        out = f.process(Uplink(t0=T0 + 1 + 5 * k, segments=(Segment(0, 5.0, 0.0, 0.0),),
                               fix=_fix_at(n, e, 1.0, None)), FRAME)
        outcomes.extend(out.fixes)
    assert [(o.accepted, o.reinitialised) for o in outcomes] == [
        (False, True), (True, False), (False, False), (False, False)]
    assert f.x[0] == pytest.approx(60.25, abs=0.5)
    s = f.summary()
    assert s["reinitialisations"] == 1 and s["outliers_rejected"] == 2
    # the same start with the rule off: the origin holds until three fixes reject it
    g = BadgeFilter(FilterConfig(reinit_after_rejections_of_origin=3))
    g.process(Uplink(t0=T0, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(0, 0, 0.0, 0.0)), FRAME)
    g.process(Uplink(t0=T0 + 1, segments=(Segment(0, 5.0, 0.0, 0.0),), fix=_fix_at(60.0, 0.0, 1.0, None)), FRAME)
    assert g.summary()["reinitialisations"] == 0 and g.x[0] == pytest.approx(0.0, abs=1e-9)


def test_a_position_accepted_with_its_course_dropped_does_not_end_a_run_of_rejections() -> None:
    f = _confirmed()
    # rejected, rejected, the position passes with its course dropped, rejected: the third
    # rejection of the run re-initialises (a dropped course says the heading disagrees)
    fixes = [(100.0, 0.0, None), (100.0, 0.0, None), (0.5, 0.5, 90.0), (100.0, 0.0, None)]
    outcomes = []
    for k, (n, e, course) in enumerate(fixes):
        out = f.process(Uplink(t0=T0 + 2 + 5 * k, segments=(Segment(0, 5.0, 0.0, 0.0),),
                               fix=_fix_at(n, e, 1.0, course)), FRAME)
        outcomes.extend(out.fixes)
    assert [(o.accepted, o.course_rejected) for o in outcomes[:3]] == [
        (False, False), (False, False), (True, True)]
    assert outcomes[3].reinitialised
    assert f.x[0] == pytest.approx(100.0, abs=0.01)


def _patrol_with_multipath(config: FilterConfig) -> tuple[list, np.ndarray, np.ndarray, list[float], int]:
    """The patrol with multipath (``_patrol_uplinks``) through a filter: (fix outcomes from the
    outlier on, point times from T0, point errors, the sparse fix times, the outlier's index
    among the sparse fixes)."""
    uplinks, truth, sparse, outlier = patrol_with_multipath()
    f = BadgeFilter(config)
    outcomes = []
    points = []
    for uplink in uplinks:
        out = f.process(uplink, FRAME)
        outcomes.extend(out.fixes)
        points.append(out.points)
    track = TrackPoints.concat(points)
    t = track.time_s - T0
    north = np.interp(t, truth[:, 0], truth[:, 1])
    east = np.interp(t, truth[:, 0], truth[:, 2])
    return outcomes[outlier:], t, np.hypot(track.north_m - north, track.east_m - east), sparse, 1


def test_an_accepted_multipath_fix_is_withdrawn_at_the_good_fix_after_it() -> None:
    """Held-out fleet seed 74's failure on a constructed walk: multipath after 240 s of dead
    reckoning passes the gate and pulls position and heading, and the good fixes after it fail
    the gate. The filter without the multipath fix, carried along, explains them better
    (docs/fusion.md, "Withdrawing an accepted fix"): the filter continues from it."""
    after, t, error, sparse, i = _patrol_with_multipath(FilterConfig())
    assert after[0].accepted and not after[0].withdrew_previous
    # one rejected fix is not enough to tell which of the two is the outlier; the second is
    assert not after[1].accepted
    assert after[2].accepted and after[2].withdrew_previous and not after[2].reinitialised
    assert all(o.accepted and not o.withdrew_previous for o in after[3:])
    assert error[(t > sparse[i]) & (t < sparse[i + 2])].max() > 30.0  # pulled until then
    assert error[t > sparse[i + 2]].max() < 20.0


def test_a_withdrawn_fix_is_counted_apart_from_the_rejected_ones() -> None:
    """The patrol's multipath fix, accepted then withdrawn, counts in ``fixes_withdrawn``, not
    in ``outliers_rejected``: every fix seen is used, rejected or withdrawn, once. The counters
    tell the history the filter continued on: the copy's, where the good fix the gate rejected
    in real time (its FixOutcome) was used (docs/fusion.md, "Withdrawing an accepted fix"). The
    count survives a checkpoint."""
    uplinks, _, _, outlier = patrol_with_multipath()
    f = BadgeFilter()
    outcomes = [o for u in uplinks for o in f.process(u, FRAME).fixes]
    s = f.summary()
    assert sum(o.withdrew_previous for o in outcomes) == 1 and s["fixes_withdrawn"] == 1
    assert not outcomes[outlier + 1].accepted  # in real time
    assert s["outliers_rejected"] == 0 and s["reinitialisations"] == 0  # in the history kept
    assert s["fixes_seen"] == len(outcomes) == s["fixes_used"] + s["outliers_rejected"] + s["fixes_withdrawn"]
    restored = BadgeFilter.from_bytes(f.to_bytes())
    assert restored.summary() == s
    # without the withdrawal the multipath fix stays used, and the good ones are rejected
    g = BadgeFilter(FilterConfig(withdraw_min_gap_s=0.0))
    for u in uplinks:
        g.process(u, FRAME)
    assert g.summary()["fixes_withdrawn"] == 0 and g.summary()["outliers_rejected"] >= 2


def test_a_withdrawal_after_a_withdrawal_counts_both() -> None:
    """A withdrawal whose re-processed fix starts the next copy, withdrawn to in turn: the first
    withdrawn fix is counted in that copy too (it was lost there: fixes_withdrawn 2 of 3,
    fixes_seen 19 of 20). (Walk 22 of main, two withdrawals, withdraws nothing once the R scale in
    use weighs the evidence that the prior is wrong: walk 235, three, one of them chained.)"""
    walk = make_walk(235, n_uplinks=80, fix_every=4, multipath_prob=0.3)
    f = BadgeFilter()
    outcomes = [o for u in walk.uplinks for o in f.process(u, FRAME).fixes]
    s = f.summary()
    assert sum(o.withdrew_previous for o in outcomes) == 3 == s["fixes_withdrawn"]
    assert s["fixes_seen"] == len(outcomes) == 20
    assert s["fixes_seen"] == s["fixes_used"] + s["outliers_rejected"] + s["fixes_withdrawn"]


def test_an_accepted_multipath_fix_does_not_lock_the_good_fixes_out() -> None:
    """The same walk without the withdrawal: the good fixes after the multipath fail the gate,
    and one whose position passes with its course dropped must not restart the count of
    rejections, or the track stays off for three more fixes (docs/fusion.md, "Gate")."""
    after, t, error, sparse, i = _patrol_with_multipath(FilterConfig(withdraw_min_gap_s=0.0))
    assert after[0].accepted
    assert not after[1].accepted and not after[2].accepted
    assert any(o.course_rejected for o in after[1:4])
    # recovered within 4 fixes of the outlier (on the run of rejections, not 3 in a row after
    # the dropped course: 6), and every fix from there on is used
    recovered = sparse[i + 4]
    assert any(o.reinitialised for o in after[1:5])
    assert all(o.accepted for o in after[5:])
    assert error[(t > sparse[i]) & (t < recovered)].max() > 50.0  # it was lost
    # (the outlier also pulled the gyro bias and K, which the restart keeps: "Known limits")
    assert error[t > recovered].max() < 40.0


# --- lost uplinks ------------------------------------------------------------------------

def test_gap_is_recorded_and_inflates_position_covariance() -> None:
    f = _started()
    p_before = f.P
    out = f.process(Uplink(t0=T0 + 61, segments=(Segment(0, 1.0, 0.0, 0.0),)), FRAME)
    assert [(g.start_s, g.end_s) for g in out.gaps] == [(T0 + 1.0, T0 + 61.0)]
    v = FilterConfig().max_walking_speed_m_s
    sigma_t = FilterConfig().position_sigma_m_per_sqrt_s
    assert f.P[0, 0] == pytest.approx(p_before[0, 0] + (v * 60.0) ** 2 + sigma_t**2 * 1.0, rel=1e-12)
    s = f.summary()
    assert s["gaps"] == 1 and s["gap_seconds"] == pytest.approx(60.0)
    assert out.points.accuracy_m[0] > 2.4 * v * 60.0


def test_sub_second_mismatch_is_continuity_and_overlap_is_counted() -> None:
    f = _started()  # state at T0 + 1
    out = f.process(Uplink(t0=T0 + 1, segments=(Segment(0, 2.4, 0.0, 0.0),)), FRAME)  # ends T0+3.4
    out = f.process(Uplink(t0=T0 + 3, segments=(Segment(2, 1.0, 3.0, 0.0),)), FRAME)  # t0 floor(3.4)
    assert out.gaps == [] and f.summary()["overlaps"] == 0
    assert np.all(out.points.time_s >= T0 + 3.4)  # never before the previous output
    out = f.process(Uplink(t0=T0 - 100, segments=(Segment(1, 0.5, 3.0, 0.0),)), FRAME)
    assert f.summary()["overlaps"] == 1
    assert np.all(out.points.time_s >= T0 + 4.0) and f.time_s == T0 + 4.0


# --- fix timing --------------------------------------------------------------------------

def test_fix_is_applied_at_its_own_time_inside_a_segment() -> None:
    f = _started()
    # 10 steps over 5 s from T0+1: step ends at T0+1.5, 2.0, ...; fix at offset 1.7 -> T0+2.7
    out = f.process(Uplink(t0=T0 + 1, segments=(Segment(10, 5.0, 3.0, 0.0),), fix=_fix_at(2.0, 0.0, 1.7, 0.0)), FRAME)
    times = list(out.points.time_s - T0)
    assert len(times) == 11
    assert times[:4] == pytest.approx([1.5, 2.0, 2.5, 2.7])
    assert times[4:] == pytest.approx([3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0])


def test_thesis_configuration_applies_the_fix_at_the_last_step() -> None:
    f = BadgeFilter(FilterConfig(apply_fix_at_own_time=False))
    f.process(Uplink(t0=T0, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(0, 0, 0.0, 0.0)), FRAME)
    out = f.process(Uplink(t0=T0 + 1, segments=(Segment(10, 5.0, 3.0, 0.0),), fix=_fix_at(2.0, 0.0, 1.7, 0.0)), FRAME)
    times = list(out.points.time_s - T0)
    assert times[:4] == pytest.approx([1.5, 2.0, 2.5, 2.5])


# --- robustness --------------------------------------------------------------------------

def test_data_before_initialisation_only_advances_time() -> None:
    f = BadgeFilter()
    out = f.process(Uplink(t0=T0, segments=(Segment(20, 10.0, 3.0, 30.0), Segment(0, 5.0, 0.0, 0.0))), None)
    assert len(out.points) == 0 and not f.initialised and f.time_s == T0 + 15.0
    out = f.process(Uplink(t0=T0 + 15, segments=()), None)  # empty uplink
    assert len(out.points) == 0
    # A fix without any frame cannot be used, and does not crash.
    out = f.process(Uplink(t0=T0 + 15, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=_fix_at(0, 0)), None)
    assert not f.initialised and out.fixes == []
    # first fix without course: position initialised, heading unknown until a course comes
    out = f.process(Uplink(t0=T0 + 16, segments=(Segment(4, 2.0, 3.0, 0.0),), fix=_fix_at(5, 5, 0.0, None)), FRAME)
    assert f.initialised and not f.heading_known
    assert len(out.points) == 5 and np.all(out.points.north_m == out.points.north_m[0])
    assert np.all(np.diff(out.points.accuracy_m) > 0)  # steps in an unknown direction
    out = f.process(Uplink(t0=T0 + 18, segments=(Segment(4, 2.0, 3.0, 0.0),), fix=_fix_at(5, 5, 1.0, 45.0)), FRAME)
    assert f.heading_known and math.degrees(f.x[2]) == pytest.approx(45.0, abs=0.01)
    assert f.summary()["steps"] == 8


def test_fix_only_uplink_and_degenerate_accuracies() -> None:
    f = _started()
    # no segments: the fix is applied at the end (= t0); hacc 0 and cacc 0 are floored
    out = f.process(Uplink(t0=T0 + 2, fix=_fix_at(0.3, 0.0, 4.0, 10.0, hacc_m=0.0, cacc_deg=0)), FRAME)
    assert out.fixes[0].accepted and np.isfinite(f.P).all()
    assert out.points.time_s[0] == T0 + 2
    assert f.P[0, 0] >= 0 and f.P[0, 0] < FilterConfig().min_position_sigma_m**2


def test_checkpoint_rejects_garbage() -> None:
    with pytest.raises(ValueError):
        BadgeFilter.from_bytes(b"\x01" * 10)
    data = bytearray(BadgeFilter().to_bytes())
    data[0] = 99
    with pytest.raises(ValueError):
        BadgeFilter.from_bytes(bytes(data))


# --- serialisation, determinism, batch ---------------------------------------------------

def test_checkpoint_round_trip_continues_bit_exactly() -> None:
    walk = make_walk(21, n_uplinks=50, multipath_prob=0.1, gap_prob=0.05)
    straight = BadgeFilter()
    straight_points = [straight.process(u, FRAME).points for u in walk.uplinks]
    half = len(walk.uplinks) // 2
    first = BadgeFilter()
    points = [first.process(u, FRAME).points for u in walk.uplinks[:half]]
    data = first.to_bytes()
    # stored with every uplink (docs/storage.md): keep it compact (a carried copy of the filter,
    # "Withdrawing an accepted fix" in docs/fusion.md, adds 192 bytes and those of its state
    # that differ from the filter's while it is carried, at most 496)
    assert len(data) <= (338 + 496 if first._fs[0, K.FS_SH_ACTIVE] else 338)
    restored = BadgeFilter.from_bytes(data)
    assert restored.to_bytes() == data
    assert restored.summary() == first.summary()
    points += [restored.process(u, FRAME).points for u in walk.uplinks[half:]]
    a, b = TrackPoints.concat(straight_points), TrackPoints.concat(points)
    for name in ("time_s", "north_m", "east_m", "heading_rad", "accuracy_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert restored.to_bytes() == straight.to_bytes()


def test_deterministic_bit_for_bit() -> None:
    walk = make_walk(22, n_uplinks=30, multipath_prob=0.1)
    runs = []
    for _ in range(2):
        f = BadgeFilter()
        pts = TrackPoints.concat([f.process(u, FRAME).points for u in walk.uplinks])
        runs.append((pts, f.to_bytes()))
    assert runs[0][1] == runs[1][1]
    np.testing.assert_array_equal(runs[0][0].north_m, runs[1][0].north_m)
    np.testing.assert_array_equal(runs[0][0].accuracy_m, runs[1][0].accuracy_m)


def test_batch_equals_one_by_one() -> None:
    walks = [make_walk(30 + i, n_uplinks=20, multipath_prob=0.1, gap_prob=0.05) for i in range(4)]
    singles = []
    for w in walks:
        f = BadgeFilter()
        pts = TrackPoints.concat([f.process(u, FRAME).points for u in w.uplinks])
        singles.append((pts, f.to_bytes()))
    filters = [BadgeFilter() for _ in walks]
    outputs = process_batch(filters, [w.uplinks for w in walks], FRAME)
    for (pts, state), out, f in zip(singles, outputs, filters, strict=True):
        assert f.to_bytes() == state
        np.testing.assert_array_equal(out.points.time_s, pts.time_s)
        np.testing.assert_array_equal(out.points.east_m, pts.east_m)
    many = BadgeFilter()
    out = many.process_many(walks[0].uplinks, FRAME)
    assert many.to_bytes() == singles[0][1] and len(out.points) == len(singles[0][0])


def test_filter_tracks_a_simulated_walk() -> None:
    # Loose sanity bound: a broken filter (wrong sign, units) is off by tens of metres. One steady
    # step style (the amplitude within +-1.3 % in A^(1/4)), so dK can settle.
    walk = make_walk(3, n_uplinks=80, amplitude_range=(3.7, 4.1))
    f = BadgeFilter()
    pts = TrackPoints.concat([f.process(u, FRAME).points for u in walk.uplinks])
    tn, te = walk.truth_at(pts.time_s)
    err = np.hypot(pts.north_m - tn, pts.east_m - te)
    assert np.percentile(err, 95) < 15.0
    assert np.mean(err <= pts.accuracy_m) > 0.85
    s = f.summary()
    # the estimated calibration is within 3 of its own sigmas of the generator's truth
    assert abs(s["gyro_bias_deg_s"] - 0.5) < 3 * s["gyro_bias_sigma_deg_s"]
    assert abs(s["step_constant_k"] - 0.46) < 3 * s["step_constant_sigma"]
    assert s["step_constant_sigma"] < 0.03  # and it did learn: the prior sigma was 0.1


def test_long_gap_loses_the_heading_until_a_course_comes() -> None:
    f = _started(course_deg=90.0)
    f.process(Uplink(t0=T0 + 1, segments=(Segment(10, 5.0, 3.0, 0.0),)), FRAME)
    assert f.heading_known
    out = f.process(Uplink(t0=T0 + 1206, segments=(Segment(10, 5.0, 3.0, 0.0),)), FRAME)  # 20 min lost
    assert out.gaps and not f.heading_known
    assert np.all(out.points.east_m == out.points.east_m[0])  # no direction to move along
    out = f.process(Uplink(t0=T0 + 1211, segments=(Segment(2, 1.0, 3.0, 0.0),), fix=_fix_at(0, 2400, 0.5, 180.0)),
                    FRAME)
    assert f.heading_known and math.degrees(f.x[2]) == pytest.approx(180.0, abs=0.01)


def test_non_finite_fix_is_ignored_not_poisoning_the_state() -> None:
    f = _started()
    bad = Fix(0.5, float("nan"), 0.0, 0, 3.0, None, None)
    out = f.process(Uplink(t0=T0 + 1, segments=(Segment(0, 1.0, 0.0, 0.0),), fix=bad), FRAME)
    assert out.fixes == [] and np.isfinite(f.x).all() and np.isfinite(f.P).all()
    fresh = BadgeFilter()
    fresh.process(Uplink(t0=T0, fix=Fix(0.0, 0.0, float("inf"), 0, 3.0, 10.0, 4)), FRAME)
    assert not fresh.initialised


def test_summary_is_json_safe_before_and_after_initialisation() -> None:
    import json

    f = BadgeFilter()
    before = json.loads(json.dumps(f.summary(), allow_nan=False))
    assert before["initialised"] is False and before["heading_deg"] is None and before["time_s"] is None
    walk = make_walk(2, n_uplinks=10)
    for u in walk.uplinks:
        f.process(u, FRAME)
    after = json.loads(json.dumps(f.summary(), allow_nan=False))
    for key in ("heading_deg", "gyro_bias_deg_s", "step_constant_k", "sigma_position_m", "outliers_rejected",
                "reinitialisations", "gaps", "gap_seconds", "steps", "fixes_used"):
        assert after[key] is not None
    assert 0.0 <= after["heading_deg"] < 360.0
