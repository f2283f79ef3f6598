"""FilterPy's ExtendedKalmanFilter running the same model is the oracle: equal to 1e-9."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion import simulator
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from tests.fusion._ekf_helpers import FRAME, Oracle, make_walk


def _compare(walk_uplinks, config: FilterConfig | None = None) -> tuple[BadgeFilter, Oracle]:
    ours = BadgeFilter(config)
    points = []
    fixes = []
    for uplink in walk_uplinks:
        output = ours.process(uplink, FRAME)
        points.append(output.points)
        fixes.extend(output.fixes)
    oracle = Oracle(config)
    for uplink in walk_uplinks:
        oracle.process(uplink, FRAME)

    t = np.concatenate([p.time_s for p in points])
    n = np.concatenate([p.north_m for p in points])
    e = np.concatenate([p.east_m for p in points])
    psi = np.concatenate([p.heading_rad for p in points])
    assert len(t) == len(oracle.points) > 100
    o_t = np.array([p[0] for p in oracle.points])
    o_x = np.array([p[1] for p in oracle.points])
    np.testing.assert_array_equal(t, o_t)
    np.testing.assert_allclose(n, o_x[:, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(e, o_x[:, 1], rtol=0, atol=1e-9)
    dpsi = (psi - o_x[:, 2] + math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(dpsi)) < 1e-9
    # Final full state and covariance.
    x_o, p_o = oracle.points[-1][1], oracle.points[-1][2]
    np.testing.assert_allclose(ours.x[[0, 1, 3, 4]], x_o[[0, 1, 3, 4]], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ours.P, p_o, rtol=1e-9, atol=1e-12)
    # Gate statistics.
    nis = [f.nis for f in fixes if not f.initialised]
    np.testing.assert_allclose(nis, oracle.nis, rtol=1e-9, atol=1e-12)
    s = ours.summary()
    assert s["outliers_rejected"] == oracle.counts["outliers"]
    assert s["reinitialisations"] == oracle.counts["reinits"]
    assert s["fixes_used"] == oracle.counts["fixes_used"]
    assert s["steps"] == oracle.counts["steps"]
    assert s["gaps"] == oracle.counts["gaps"]
    assert s["zero_rate_updates"] == oracle.counts["zaru_used"]
    assert s["zero_rate_rejected"] == oracle.counts["zaru_rejected"]
    assert s["step_style_changes"] == oracle.counts["style_changes"]
    assert s["courses_rejected"] == oracle.counts["courses_rejected"]
    assert s["fixes_withdrawn"] == oracle.counts["withdrawn"]
    assert s["fixes_seen"] == oracle.counts["fixes_seen"] == sum(1 for u in walk_uplinks if u.fix is not None)
    # The noise learnt, and the evidence for it against the prior.
    assert s["hacc_scale"] == pytest.approx(math.sqrt(oracle.r_scale()), rel=1e-9)
    assert s["hacc_scale_evidence"] == pytest.approx(oracle.r_scale_probability(), rel=1e-9)
    return ours, oracle


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_equal_to_filterpy_over_whole_walks(seed: int) -> None:
    walk = make_walk(seed, n_uplinks=60, multipath_prob=0.1, gap_prob=0.05)
    ours, _ = _compare(walk.uplinks)
    assert ours.summary()["fixes_used"] > 10


@pytest.mark.parametrize(("seed", "n_uplinks", "multipath"), [(7, 60, 0.15), (27, 60, 0.15), (235, 80, 0.3)])
def test_equal_to_filterpy_when_an_accepted_fix_is_withdrawn(seed: int, n_uplinks: int, multipath: float) -> None:
    # sparse fixes (every 4th uplink) with multipath: the filter withdraws an accepted fix at
    # the second rejected one after it (docs/fusion.md, "Withdrawing an accepted fix"); seed 235
    # three times, once to a copy started at the withdrawal before (its counters)
    walk = make_walk(seed, n_uplinks=n_uplinks, fix_every=4, multipath_prob=multipath)
    ours = BadgeFilter()
    withdrawn = sum(o.withdrew_previous for u in walk.uplinks for o in ours.process(u, FRAME).fixes)
    assert withdrawn >= 1
    _compare(walk.uplinks)


def test_equal_to_filterpy_with_long_gaps_that_lose_the_heading() -> None:
    walk = make_walk(13, n_uplinks=50, gap_prob=0.1, gap_range_s=(700, 1500))
    ours, oracle = _compare(walk.uplinks)
    assert ours.summary()["gaps"] >= 2


def test_equal_to_filterpy_when_first_fix_has_no_course() -> None:
    walk = make_walk(7, n_uplinks=40, first_fix_course=False, no_course_prob=0.5)
    ours, oracle = _compare(walk.uplinks)
    assert ours.heading_known and oracle.heading_known


def test_equal_to_filterpy_in_thesis_configuration() -> None:
    walk = make_walk(11, n_uplinks=40)
    _compare(walk.uplinks, FilterConfig(apply_fix_at_own_time=False))


def test_equal_to_filterpy_with_repeated_outliers() -> None:
    # Many multipath fixes: rejections, and re-initialisations after three in a row.
    walk = make_walk(5, n_uplinks=80, fix_every=1, multipath_prob=0.6)
    ours, _ = _compare(walk.uplinks)
    summary = ours.summary()
    assert summary["outliers_rejected"] > 5
    assert summary["reinitialisations"] >= 1


@pytest.mark.parametrize("turn_place", [True, False], ids=["placed", "spread"])
@pytest.mark.parametrize("scenario", ["thesis", "fleet", "shift"])
def test_equal_to_filterpy_on_simulator_walks(scenario: str, turn_place: bool) -> None:
    """The simulator's corners close segments at +-15 deg: the oracle models the even spread
    (the real-time default) and the placed turn (``segment_turn_place``, the distance replay's
    ``hindsight_config``)."""
    if scenario == "thesis":
        sc = simulator.thesis_scenario()
    elif scenario == "fleet":
        sc = simulator.fleet_scenario(3, 900.0)
    else:  # stops with turns in place (ZARU rejections) and a step-style change
        sc = dataclasses.replace(simulator.shift_scenario(), duration_s=1200.0)
    walk = simulator.simulate(sc, 4 if scenario != "shift" else 0, start_time_s=1_760_000_000, frame=FRAME)
    closed = [
        (i, j) for i, u in enumerate(walk.uplinks) for j, seg in enumerate(u.segments)
        if seg.steps > 1 and abs(seg.dheading_deg) >= 15.0
    ]
    followers = [(i, j) for i, j in closed if j + 1 < len(walk.uplinks[i].segments)
                 and walk.uplinks[i].segments[j + 1].steps > 0]
    assert len(closed) >= 2 and followers  # both places occur
    ours, _ = _compare(walk.uplinks, FilterConfig(segment_turn_place=turn_place))
    assert ours.summary()["steps"] > 300
    if scenario != "thesis":
        # one update per stand (docs/fusion.md), rejections per turning segment or stand
        assert ours.summary()["zero_rate_rejected"] >= 1 and ours.summary()["zero_rate_updates"] >= 2
    if scenario == "shift":
        assert ours.summary()["step_style_changes"] >= 1


def test_equal_to_filterpy_when_courses_disagree_with_the_heading() -> None:
    """Courses 60 deg off for a while: dropped at the gate, then the heading restarts on them."""
    walk = make_walk(9, n_uplinks=60, fix_every=1, no_course_prob=0.0)
    uplinks = []
    for i, uplink in enumerate(walk.uplinks):
        fix = uplink.fix
        if 20 <= i < 27 and fix is not None and fix.course_deg is not None:
            course = round((fix.course_deg + 60.0) % 360.0, 2) % 360.0
            uplink = dataclasses.replace(uplink, fix=dataclasses.replace(fix, course_deg=course))
        uplinks.append(uplink)
    ours, _ = _compare(uplinks)
    assert ours.summary()["courses_rejected"] >= 3
