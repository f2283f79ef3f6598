"""The GNSS receiver: attempts on the scenario's fix schedule, each a fix (true position plus
an error) or a failure, and what happened at each attempt (for tests and benchmarks)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.random import Generator

from fusion.geodesy import LocalFrame
from fusion.simulator.scenario import Scenario, interval_at, schedule_times
from fusion.simulator.sensing import TICKS_PER_S, ceil_tick, quantise
from fusion.simulator.sensor_model import SensorModel
from fusion.uplink import Fix

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class FixTruth:
    """What happened at one GNSS attempt (for tests and benchmarks)."""

    time_s: float  # Unix seconds
    failed: bool
    outlier: bool
    true_north_m: float
    true_east_m: float
    error_north_m: float  # reported minus true (before the 1e-7 deg quantisation)
    error_east_m: float
    hacc_m: float  # reported 1-sigma
    course_error_deg: float | None


@dataclass(slots=True)
class Attempt:
    tick: int
    failed: bool
    outlier: bool


def draw_attempts(scenario: Scenario, n_ticks: int, rng: Generator) -> list[Attempt]:
    """GNSS attempts: scheduled time + time to fix, on the 0.1 s tick grid."""
    s = scenario.sensors
    attempts: list[Attempt] = []
    for t_sched in schedule_times(scenario.fix_schedule, scenario.duration_s):
        interval = interval_at(scenario.fix_schedule, t_sched)
        if interval <= 5.0:
            ttff = rng.uniform(0.1, min(s.tracking_ttff_max_s, interval - 0.1))
        else:
            ttff = rng.uniform(s.duty_ttff_min_s, min(s.duty_ttff_max_s, interval - 1.0))
        tick = min(ceil_tick(t_sched + ttff), n_ticks)
        failed = rng.random() < s.fix_failure_rate
        outlier = (not failed) and rng.random() < s.outlier_rate
        attempts.append(Attempt(tick, failed, outlier))
    return attempts


def gnss_fix(
    attempt: Attempt,
    track: tuple[FloatArray, FloatArray, FloatArray],
    walking_ticks: Sequence[tuple[int, int]],
    start_time_s: int,
    frame: LocalFrame,
    s: SensorModel,
    rng: Generator,
) -> tuple[Fix | None, FixTruth]:
    """One GNSS attempt: the true position plus an error of sigma ``gnss_sigma_scale`` x the
    reported hacc."""
    t = attempt.tick / TICKS_PER_S
    rel_time, north, east = track  # truth samples, time relative to the walk start
    true_n = float(np.interp(t, rel_time, north))
    true_e = float(np.interp(t, rel_time, east))
    hacc = quantise(float(rng.uniform(s.hacc_min_m, s.hacc_max_m)), 100)
    err_n, err_e = hacc * s.gnss_sigma_scale * rng.standard_normal(2)
    if attempt.outlier:
        magnitude = rng.uniform(s.outlier_min_m, s.outlier_max_m)
        bearing = rng.uniform(0.0, 2.0 * math.pi)
        err_n += magnitude * math.cos(bearing)
        err_e += magnitude * math.sin(bearing)
    course_noise = float(s.course_sigma_deg * rng.standard_normal())
    alt_noise = float(s.alt_sigma_m * rng.standard_normal())
    if attempt.failed:
        return None, FixTruth(
            start_time_s + t, True, False, true_n, true_e, 0.0, 0.0, 0.0, None
        )
    # Course over ground: direction of the true motion over the last second, while moving.
    walking = any(a < attempt.tick <= b for a, b in walking_ticks)
    back_n = float(np.interp(t - 1.0, rel_time, north))
    back_e = float(np.interp(t - 1.0, rel_time, east))
    moved = math.hypot(true_n - back_n, true_e - back_e)
    course: float | None = None
    cacc: int | None = None
    course_error: float | None = None
    if walking and moved >= s.course_min_speed_m_s:
        true_course = math.degrees(math.atan2(true_e - back_e, true_n - back_n))
        raw = round(((true_course + course_noise) % 360.0) * 100) % 36000
        course = raw / 100
        cacc = int(min(max(round(s.course_sigma_deg), 0), 254))
        course_error = (course - true_course + 180.0) % 360.0 - 180.0
    lat, lon = frame.to_geodetic(true_n + err_n, true_e + err_e)
    alt = int(min(max(round(frame.alt0_m + alt_noise), -32768), 32767))
    fix = Fix(
        offset_s=0.0,  # set per uplink
        lat=quantise(float(lat), 10_000_000),
        lon=quantise(float(lon), 10_000_000),
        alt_m=alt,
        hacc_m=hacc,
        course_deg=course,
        cacc_deg=cacc,
    )
    return fix, FixTruth(
        start_time_s + t, False, attempt.outlier, true_n, true_e, float(err_n), float(err_e),
        hacc, course_error,
    )
