"""Noise learnt per badge (docs/fusion.md, "Noise learnt per badge"): a loose regression on a few
seeds of the ``low`` and ``high`` sensor profiles, and the bounds that keep it sane.

Not the benchmark (bench/accuracy.py, 20 seeds per profile): it is there so that an adaptation
that diverges, sticks at a bound or stops learning fails CI.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusion import _kernel as K
from fusion.baselines import run_filter
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.simulator import (
    Scenario,
    SimulatedWalk,
    fleet_scenario,
    shift_scenario,
    simulate,
    thesis_scenario,
)
from fusion.simulator.profiles import sensor_profile
from fusion.smoother import smooth
from fusion.track import TrackPoints
from fusion.uplink import Segment, Uplink

FRAME = LocalFrame(-27.6, -48.52, 10.0)
START = 1_765_540_800
CASES = [("thesis", p, s) for p in ("low", "high") for s in (1, 2, 3)] + [
    ("shift", p, s) for p in ("low", "high") for s in (1, 2)
]


def _walk(name: str, profile: str, seed: int) -> SimulatedWalk:
    scenario: Scenario = thesis_scenario() if name == "thesis" else shift_scenario()
    scenario = dataclasses.replace(scenario, sensors=sensor_profile(profile, seed))
    return simulate(scenario, seed, start_time_s=START, frame=FRAME)


def _errors(walk: SimulatedWalk, points: TrackPoints) -> np.ndarray:
    north, east = walk.truth.position_at(points.time_s)
    return np.hypot(points.north_m - north, points.east_m - east)


@pytest.mark.parametrize("profile", ["low", "high"])
def test_learnt_noise_matches_the_sensors_and_the_circle_stays_honest(profile: str) -> None:
    errors: dict[str, list[np.ndarray]] = {"ours": [], "oracle": [], "ours_sm": [], "oracle_sm": []}
    covered = []
    for name, case_profile, seed in CASES:
        if case_profile != profile:
            continue
        walk = _walk(name, profile, seed)
        true_scale = walk.scenario.sensors.gnss_sigma_scale
        ours = run_filter(walk.uplinks, FRAME)
        learnt = ours.summary["hacc_scale"]
        assert isinstance(learnt, float)
        # Within 35 % of the truth (20 seeds: 4-18 % RMS, bench/RESULTS.md), never at a bound.
        assert learnt == pytest.approx(true_scale, rel=0.35), (name, seed)
        assert 0.4 < learnt < 3.0
        oracle = FilterConfig(adapt_noise=False, hacc_scale=true_scale)
        error = _errors(walk, ours.points)
        errors["ours"].append(error)
        covered.append(error <= ours.points.accuracy_m)
        errors["oracle"].append(_errors(walk, run_filter(walk.uplinks, FRAME, oracle).points))
        errors["ours_sm"].append(_errors(walk, smooth(None, walk.uplinks, FRAME)))
        errors["oracle_sm"].append(_errors(walk, smooth(None, walk.uplinks, FRAME, oracle)))
    p95 = {k: float(np.percentile(np.concatenate(v), 95)) for k, v in errors.items()}
    # Loose: 1.25x the oracle told the true hacc scale (goal 1.10 over 20 seeds); a diverging
    # adaptation is far beyond, so is one stuck at a bound (coverage too).
    assert p95["ours"] <= 1.25 * p95["oracle"]
    assert p95["ours_sm"] <= 1.25 * p95["oracle_sm"]
    assert 0.85 <= float(np.concatenate(covered).mean()) <= 0.995


def test_learnt_scale_is_bounded_when_hacc_is_far_off() -> None:
    for scale, bound in ((12.0, 3.0), (0.05, 0.4)):
        sensors = dataclasses.replace(sensor_profile("nominal", 0), gnss_sigma_scale=scale,
                                      outlier_rate=0.0)
        walk = simulate(dataclasses.replace(thesis_scenario(), sensors=sensors), 1,
                        start_time_s=START, frame=FRAME)
        run = run_filter(walk.uplinks, FRAME)
        assert run.summary["hacc_scale"] == pytest.approx(bound)


def test_learnt_scale_survives_the_checkpoint_and_does_not_move_without_fixes() -> None:
    walk = _walk("thesis", "low", 1)
    flt = BadgeFilter()
    for uplink in walk.uplinks[:150]:  # the 1 Hz phase: the scale is learnt
        flt.process(uplink, FRAME)
    learnt = flt.summary()["hacc_scale"]
    assert learnt == pytest.approx(0.6, rel=0.3)
    restored = BadgeFilter.from_bytes(flt.to_bytes())
    assert restored.summary()["hacc_scale"] == learnt
    # An hour standing, no fixes: nothing to learn from, the scale stays.
    t0 = int(restored.time_s or 0)
    for i in range(120):
        restored.process(Uplink(t0=t0 + 30 * i, segments=(Segment(0, 30.0, 0.0, 0.5),)), FRAME)
    assert restored.summary()["hacc_scale"] == learnt


def test_fixed_tuning_ignores_what_the_fixes_say() -> None:
    walk = _walk("thesis", "high", 2)
    fixed = run_filter(walk.uplinks, FRAME, FilterConfig(adapt_noise=False, hacc_scale=1.5))
    assert fixed.summary["hacc_scale"] == pytest.approx(1.5)


def test_the_shift_dense_fixes_teach_the_scale_without_the_pull_of_the_prior() -> None:
    # 24 fixes 5 s apart, the first ones against a prediction that cannot check them. The
    # information-weighted matching counts each for what it can tell (20 seeds: 10 % RMS, the
    # sampling bound of 48 squared errors); the variational-Bayes update counted each as a whole
    # fix confirming the scale in use and stayed near the prior 1 (0.60 true: 0.70 learnt).
    weighted, unweighted = [], []
    for seed in (1, 2, 3):
        walk = _walk("shift", "low", seed)
        true_scale = walk.scenario.sensors.gnss_sigma_scale
        for config, out in ((FilterConfig(), weighted),
                            (FilterConfig(noise_information_weighting=False), unweighted)):
            learnt = run_filter(walk.uplinks, FRAME, config).summary["hacc_scale"]
            assert isinstance(learnt, float)
            out.append(learnt / true_scale - 1.0)
    assert max(abs(e) for e in weighted) < 0.10
    assert min(unweighted) > 0.10  # the pull of the prior that the weighting removes


def test_a_fix_the_prediction_cannot_check_teaches_almost_nothing() -> None:
    params = FilterConfig().kernel_parameters()
    x, p = np.zeros(5), np.eye(5)
    hacc2 = 9.0
    for prior_var_m2, most in ((900.0, 1e-3), (0.0, 1.0)):  # 240 s of dead reckoning; none
        fs = np.zeros(K.N_FS)
        K.learn_hacc_scale(fs, params, hacc2, x, p, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)  # prior + 1
        alpha, beta = fs[K.FS_R_ALPHA], fs[K.FS_R_BETA]
        # innovation of 40 m per axis: far beyond the fix's own 3 m, all of it the prediction's
        K.learn_hacc_scale(fs, params, hacc2, x, p, 0.0, 0.0, prior_var_m2, 1.0, 40.0, 40.0)
        weight = fs[K.FS_R_ALPHA] - FilterConfig().noise_forgetting * alpha
        assert weight == pytest.approx((hacc2 / (prior_var_m2 + hacc2)) ** 2, rel=1e-12)
        assert weight <= most
        moved = fs[K.FS_R_BETA] / fs[K.FS_R_ALPHA] - beta / alpha
        if prior_var_m2 > 0.0:
            assert abs(moved) < 0.01  # 40 m where 30 m were expected: the scale barely moves
        else:
            assert moved > 10.0  # the same innovation against a known position: a bad receiver


@pytest.mark.parametrize("profile", ["low", "high"])
def test_the_step_constant_remembered_per_style_helps_and_never_diverges(profile: str) -> None:
    # Fleet walks change style every 5-20 min, often back to one seen before (docs/fusion.md,
    # "Step constant per style"). Seeds 2 and 4 return to a style: the remembered K must lower
    # the real-time p95 there, and nowhere may it cost more than noise.
    with_memory, without = [], []
    for seed in (1, 2, 4):
        scenario = dataclasses.replace(fleet_scenario(seed, 3600.0),
                                       sensors=sensor_profile(profile, seed))
        walk = simulate(scenario, seed, start_time_s=START, frame=FRAME)
        for config, out in ((FilterConfig(), with_memory),
                            (FilterConfig(style_memory=False), without)):
            run = run_filter(walk.uplinks, FRAME, config)
            out.append(float(np.percentile(_errors(walk, run.points), 95)))
    assert all(a <= 1.02 * b for a, b in zip(with_memory, without, strict=True))
    assert sum(with_memory) < sum(without)


def _multipath_at_switch_on(walk: SimulatedWalk) -> list[Uplink]:
    """The walk's uplinks with multipath at switch-on: the first fix (the origin) displaced by
    25 m and the fourth by 34 m (held-out shift seed 38 starts like this: docs/fusion.md,
    "Initialisation")."""
    offsets_m = {0: (25.0, 0.0), 3: (-20.0, 28.0)}
    uplinks, k = list(walk.uplinks), 0
    for i, uplink in enumerate(uplinks):
        if uplink.fix is None:
            continue
        if k in offsets_m:
            north, east = FRAME.ned_of_fix(uplink.fix.lat, uplink.fix.lon, uplink.fix.alt_m)
            lat, lon = FRAME.to_geodetic(north + offsets_m[k][0], east + offsets_m[k][1])
            fix = dataclasses.replace(uplink.fix, lat=float(lat), lon=float(lon))
            uplinks[i] = dataclasses.replace(uplink, fix=fix)
        k += 1
    return uplinks


def test_a_multipath_origin_is_replaced_and_teaches_the_scale_nothing() -> None:
    # A fix that rejects an origin no fix has confirmed replaces it: the origin is one fix against
    # one. Otherwise the next fix is accepted half-way between them, the good fixes then look like
    # large innovations and the R scale learns them as noise (shift `high` seed 1 without the
    # rule: scale 2.09 where the clean start learns 1.34, track 14 m off in the dense phase).
    for seed in (1, 2, 3, 4):
        scenario = dataclasses.replace(shift_scenario(), sensors=sensor_profile("high", seed))
        walk = simulate(scenario, seed, start_time_s=START, frame=FRAME)
        clean = run_filter(walk.uplinks, FRAME)
        bad = run_filter(_multipath_at_switch_on(walk), FRAME)
        ratio = bad.summary["hacc_scale"] / clean.summary["hacc_scale"]
        assert 1 / 1.2 < ratio < 1.2, (seed, ratio)
        worst_clean, worst_bad = (  # in the dense phase after its first 30 s
            float(np.max(_errors(walk, run.points)[
                (run.points.time_s > START + 30) & (run.points.time_s <= START + 130)]))
            for run in (clean, bad))
        assert worst_bad <= 1.25 * worst_clean + 3.0, (seed, worst_bad, worst_clean)
        # the second fix rejects the origin and replaces it
        assert bad.summary["reinitialisations"] > clean.summary["reinitialisations"]


def test_the_scale_moves_from_the_prior_only_as_far_as_the_evidence_says_it_is_wrong() -> None:
    # docs/fusion.md, "Evidence that the prior is wrong". On `nominal` the prior is the truth and
    # the 24 dense fixes of a shift learn it with their sampling error (10-17 % on these seeds):
    # the evidence against the prior stays below even and the scale in use stays nearer 1. On
    # `low` (0.6) and `high` (1.4-1.8) the evidence grows fast and the learnt scale is used.
    learnt_error, used_error = [], []
    for seed in range(1, 8):
        walk = _walk("shift", "nominal", seed)
        summary = run_filter(walk.uplinks, FRAME).summary
        alone = run_filter(walk.uplinks, FRAME, FilterConfig(noise_model_averaging=False)).summary
        assert isinstance(summary["hacc_scale_evidence"], float)
        assert summary["hacc_scale_evidence"] < 0.5
        assert alone["hacc_scale_evidence"] == 1.0 and alone["hacc_scale"] == alone["hacc_scale_learnt"]
        learnt_error.append(abs(float(alone["hacc_scale"]) - 1.0))  # type: ignore[arg-type]
        used_error.append(abs(float(summary["hacc_scale"]) - 1.0))  # type: ignore[arg-type]
    assert max(learnt_error) > 0.09
    assert sum(used_error) < 0.6 * sum(learnt_error)
    for name, profile, seed in CASES:
        summary = run_filter(_walk(name, profile, seed).uplinks, FRAME).summary
        evidence = summary["hacc_scale_evidence"]
        assert isinstance(evidence, float) and evidence > (0.99 if name == "thesis" else 0.85)
        assert summary["hacc_scale"] == pytest.approx(summary["hacc_scale_learnt"], rel=0.05)


def test_the_evidence_kept_fix_by_fix_is_the_closed_form_bayes_factor() -> None:
    # Without forgetting, the log odds accumulated fix by fix (each fix's predictive under the
    # inverse-gamma posterior so far against its likelihood at the prior scale) are the Bayes
    # factor of the whole posterior against the prior, the formula older checkpoints load with.
    from fusion.ekf import _log_odds_of

    config = FilterConfig(noise_forgetting=1.0)
    for profile in ("low", "nominal", "high"):
        flt = BadgeFilter(config)
        for uplink in _walk("thesis", profile, 2).uplinks:
            flt.process(uplink, FRAME)
        odds = flt._fs[0, K.FS_R_LOG_ODDS]
        assert odds != 0.0
        assert _log_odds_of(flt._fs[0], config) == pytest.approx(odds, rel=1e-9, abs=1e-9)
