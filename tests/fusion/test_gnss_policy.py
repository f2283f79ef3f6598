"""The predicted-interval GNSS policy: radius growth, interval choice and the downlink budget."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fusion.config import FilterConfig
from fusion.downlink_budget import DAY_S, BudgetSettings, DownlinkBudget
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.gnss_policy import IntervalPolicy, PolicySettings
from fusion.radius_growth import predicted_radius_m, walking_time_to_radius_s
from fusion.simulator import GnssAttempts, shift_scenario, simulate_gnss_attempts, thesis_scenario
from fusion.uplink import Segment

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START_S = 1_765_540_800


def _attempts(scenario_name: str, seed: int) -> GnssAttempts:
    scenario = {"thesis": thesis_scenario, "shift": shift_scenario}[scenario_name]()
    return simulate_gnss_attempts(scenario, seed, start_time_s=START_S, frame=FRAME)


def _max_in_any_day(times_s: list[float]) -> int:
    times = np.asarray(times_s)
    return max((int(((times >= t) & (times < t + DAY_S)).sum()) for t in times), default=0)


def test_budget_never_exceeds_its_daily_allowance_in_any_24_hours() -> None:
    settings = BudgetSettings(per_day=10, burst=3.0, wear_day_s=8 * 3600.0)
    budget = DownlinkBudget(settings, now_s=0.0)
    spent = [t for t in np.arange(0.0, 4 * DAY_S, 30.0) if budget.try_spend(float(t))]
    assert _max_in_any_day(spent) == 10  # the allowance is used, never exceeded
    assert spent[:4] == [0.0, 30.0, 60.0, spent[3]] and spent[3] > 60.0  # a burst of 3, then paced
    assert budget.sent_in_last_day(4 * DAY_S) <= 10


def test_budget_pacing_spreads_a_day_over_the_wear_day() -> None:
    budget = DownlinkBudget(BudgetSettings(per_day=10, burst=1.0, wear_day_s=10 * 3600.0), now_s=0.0)
    spent = [t for t in np.arange(0.0, 10 * 3600.0, 30.0) if budget.try_spend(float(t))]
    gaps = np.diff(spent)
    assert len(spent) == 10
    assert gaps.min() >= 3600.0 - 30.0  # one token an hour


def test_a_still_wearer_radius_does_not_grow() -> None:
    p = np.diag([4.0, 4.0, math.radians(3.0) ** 2, math.radians(0.01) ** 2, 0.01**2])
    config = FilterConfig()
    still = predicted_radius_m(p, 0.3, 1.3, 1.9, 0.0, config)
    # Ten minutes standing: only the per-second position random walk (0.02 m/sqrt(s)) grows it.
    assert predicted_radius_m(p, 0.3, 0.0, 0.0, 600.0, config) == pytest.approx(still, rel=0.05)
    assert predicted_radius_m(p, 0.3, 1.3, 1.9, 120.0, config) > 2.0 * still
    tau_s = walking_time_to_radius_s(p, 0.3, 1.3, 1.9, 10.0, config)
    assert predicted_radius_m(p, 0.3, 1.3, 1.9, tau_s, config) == pytest.approx(10.0, rel=0.02)
    assert walking_time_to_radius_s(p, 0.3, 1.3, 1.9, 1.0, config) == 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_predicted_growth_follows_the_filter_while_walking(seed: int) -> None:
    """From the covariance at the end of the thesis walk's dense phase, the predicted radius
    after 60-180 s of open-loop walking is within a factor 1.6 of what the filter reports (the
    prediction walks straight on: the filter's turn-induced noise at the walk's corners is not in
    it)."""
    attempts = _attempts("thesis", seed)
    badge_filter = BadgeFilter()
    start: tuple[np.ndarray, np.ndarray, float] | None = None
    checked = 0
    for uplink in attempts.walk.uplinks:
        dense = uplink.fix_time_s is not None and uplink.fix_time_s < attempts.dense_until_s
        points = badge_filter.process(uplink if dense else replace(uplink, fix=None), FRAME).points
        if start is None and uplink.end_s >= attempts.dense_until_s:
            start = (badge_filter.P, badge_filter.x, uplink.end_s)
            continue
        if start is not None and 60.0 <= uplink.end_s - start[2] <= 180.0:
            p, x, t0 = start
            predicted = predicted_radius_m(p, float(x[2]), 1.3, 1.9, uplink.end_s - t0, badge_filter.config)
            assert 1 / 1.6 <= predicted / float(points.accuracy_m[-1]) <= 1.6
            checked += 1
    assert checked >= 4


def _closed_loop(attempts: GnssAttempts, settings: PolicySettings) -> tuple[list[float], list[int]]:
    """The policy on a walk, every attempt kept (the commands' effect does not matter here)."""
    badge_filter = BadgeFilter()
    policy = IntervalPolicy(settings, badge_interval_s=240.0, now_s=attempts.dense_until_s)
    sent_s: list[float] = []
    intervals: list[int] = []
    for uplink in attempts.walk.uplinks:
        output = badge_filter.process(uplink, FRAME)
        if uplink.end_s < attempts.dense_until_s:
            continue
        applied = uplink.fix_time_s if output.fixes and output.fixes[0].accepted else None
        command = policy.after_uplink(segments=uplink.segments, end_s=uplink.end_s, fix_time_s=applied,
                                      filter_state=badge_filter, received_s=uplink.end_s + 2.0)
        if command is not None:
            sent_s.append(uplink.end_s + 2.0)
            intervals.append(command)
    return sent_s, intervals


def test_policy_never_exceeds_the_daily_downlink_budget() -> None:
    """A greedy setting (any mismatch is worth a downlink, no hold, the allowance refilled every
    few minutes) is still held to 3 downlinks in 24 h; with a larger allowance the same walk
    spends more, so the budget is what stops it."""
    attempts = _attempts("shift", 0)
    greedy = PolicySettings(target_m=6.0, min_gain=0.0, hold_s=0.0, rounding_s=1.0,
                            budget=BudgetSettings(per_day=3, burst=3.0, wear_day_s=600.0))
    sent_s, intervals = _closed_loop(attempts, greedy)
    assert _max_in_any_day(sent_s) == 3
    assert all(60 <= interval <= 1800 for interval in intervals)
    unbounded = replace(greedy, budget=BudgetSettings(per_day=1000, burst=1000.0, wear_day_s=600.0))
    assert len(_closed_loop(attempts, unbounded)[0]) > 3


def test_interval_follows_the_target_and_the_walking_share() -> None:
    attempts = _attempts("shift", 1)
    tight = IntervalPolicy(PolicySettings(target_m=6.0), 240.0, 0.0)
    loose = IntervalPolicy(PolicySettings(target_m=20.0), 240.0, 0.0)
    badge_filter = BadgeFilter()
    for uplink in attempts.walk.uplinks:
        output = badge_filter.process(uplink, FRAME)
        applied = uplink.fix_time_s if output.fixes and output.fixes[0].accepted else None
        for policy in (tight, loose):
            policy.after_uplink(segments=uplink.segments, end_s=uplink.end_s, fix_time_s=applied,
                                filter_state=badge_filter, received_s=uplink.end_s)
    assert tight.wanted_interval_s is not None and loose.wanted_interval_s is not None
    assert tight.wanted_interval_s < loose.wanted_interval_s
    # The same covariance with a wearer who then stood for an hour: the radius will take longer
    # (in clock time) to reach the target, beyond the hour itself: the walking share fell.
    walking_share = loose.walking_share()
    before_s = loose.predicted_crossing_s
    stand = (Segment(0, 600.0, 0.0, 0.0),) * 6
    end_s = attempts.walk.uplinks[-1].end_s + 3600.0
    loose.after_uplink(segments=stand, end_s=end_s, fix_time_s=None, filter_state=badge_filter, received_s=end_s)
    assert loose.walking_share() < walking_share / 2
    assert loose.predicted_crossing_s > before_s + 3600.0


def test_no_downlink_without_an_allowance() -> None:
    policy = IntervalPolicy(PolicySettings(target_m=10.0, budget=BudgetSettings(per_day=0)), 240.0, 0.0)
    assert policy.threshold(0.0) == math.inf
    assert policy.gain(240.0) == 0.0
    assert policy.gain(60.0) == pytest.approx(0.75)


def test_policy_state_survives_a_restart_between_uplinks() -> None:
    """The pipeline keeps the policy with the badge between uplinks (JSON): restored after every
    uplink, it decides exactly as one kept in memory."""
    import json

    attempts = _attempts("shift", 2)
    settings = PolicySettings(target_m=8.0)
    kept = IntervalPolicy(settings, 240.0, attempts.walk.start_time_s)
    state = kept.state()
    badge_filter = BadgeFilter()
    decisions: list[tuple[int | None, int | None]] = []
    for uplink in attempts.walk.uplinks:
        output = badge_filter.process(uplink, FRAME)
        applied = uplink.fix_time_s if output.fixes and output.fixes[0].accepted else None
        arguments = dict(segments=uplink.segments, end_s=uplink.end_s, fix_time_s=applied,
                         filter_state=badge_filter, received_s=uplink.end_s + 2.0)
        restored = IntervalPolicy.restore(settings, json.loads(json.dumps(state)))
        decisions.append((kept.after_uplink(**arguments), restored.after_uplink(**arguments)))
        state = restored.state()
    assert all(a == b for a, b in decisions)
    assert any(a is not None for a, _ in decisions)
