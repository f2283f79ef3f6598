"""Reference trackers the filter is measured against (``bench/accuracy.py``).

1. :func:`last_fix_held`: what a plain GNSS tracker shows, the last fix received (outliers
   included: a plain tracker cannot tell), with the receiver's own 95 % circle
   ``sqrt(chi2_2(0.95)) * hacc``.
2. :func:`open_loop_pdr`: pedestrian dead reckoning with the thesis' fixed K = 0.5 and no gyro bias
   estimate, started at the first fix with a course (its position and course) and never corrected.
3. :func:`thesis_filter`: the same EKF in the thesis configuration (each fix applied at the last
   step before it, ``FilterConfig(apply_fix_at_own_time=False)``), without smoothing.

Plus :func:`run_filter`, which runs a ``BadgeFilter`` uplink by uplink and records the step
constant it had before each uplink, for the walked-distance figures.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.track import TrackPoints
from fusion.uplink import Uplink

FloatArray = npt.NDArray[np.float64]

# Radius of the 95 % circle of a circular 2-D Gaussian in units of its per-axis sigma:
# P(r <= c*sigma) = 1 - exp(-c^2/2) = 0.95  ->  c = sqrt(-2 ln 0.05).
CIRCLE95_PER_SIGMA = math.sqrt(-2.0 * math.log(0.05))
THESIS_K = 0.5


@dataclass(frozen=True, slots=True)
class StepArrays:
    """The steps of a sequence of uplinks as the filter expands them (protocol v1 semantics).

    Within a segment of n steps and duration D starting at t_s, step i (1..n) ends at
    t_s + i*D/n and the segment's heading increment is spread evenly over its steps. A segment
    with no steps still turns the heading: it appears as one entry at its end with
    ``is_step`` False, amplitude 0 and the whole increment.
    """

    time_s: FloatArray
    amplitude_ms2: FloatArray
    dheading_deg: FloatArray  # raw gyro increment attributed to this entry
    is_step: npt.NDArray[np.bool_]


def expand_steps(uplinks: Sequence[Uplink]) -> StepArrays:
    times: list[float] = []
    amplitudes: list[float] = []
    dheadings: list[float] = []
    is_step: list[bool] = []
    for uplink in uplinks:
        start = float(uplink.t0)
        for seg in uplink.segments:
            if seg.steps == 0:
                times.append(start + seg.duration_s)
                amplitudes.append(0.0)
                dheadings.append(seg.dheading_deg)
                is_step.append(False)
            for i in range(1, seg.steps + 1):
                times.append(start + i * seg.duration_s / seg.steps)
                amplitudes.append(seg.amplitude_ms2)
                dheadings.append(seg.dheading_deg / seg.steps)
                is_step.append(True)
            start += seg.duration_s
    return StepArrays(
        np.asarray(times, dtype=np.float64),
        np.asarray(amplitudes, dtype=np.float64),
        np.asarray(dheadings, dtype=np.float64),
        np.asarray(is_step, dtype=bool),
    )


def _fixes(uplinks: Sequence[Uplink], frame: LocalFrame) -> tuple[FloatArray, ...]:
    """Fix times, north, east, hacc, course (rad, NaN when absent), in uplink order."""
    rows = [
        (u.fix_time_s, u.fix.lat, u.fix.lon, u.fix.hacc_m,
         math.nan if u.fix.course_deg is None else math.radians(u.fix.course_deg))
        for u in uplinks
        if u.fix is not None
    ]
    if not rows:
        empty = np.empty(0)
        return empty, empty, empty, empty, empty
    t, lat, lon, hacc, course = (np.asarray(c, dtype=np.float64) for c in zip(*rows))
    north, east = frame.to_ned(lat, lon, frame.alt0_m)
    return t, np.atleast_1d(north), np.atleast_1d(east), hacc, course


def last_fix_held(
    uplinks: Sequence[Uplink], frame: LocalFrame, times_s: npt.ArrayLike
) -> TrackPoints:
    """Position of the latest fix at or before each time; times before the first fix dropped."""
    t_fix, north, east, hacc, course = _fixes(uplinks, frame)
    times = np.asarray(times_s, dtype=np.float64)
    order = np.argsort(t_fix, kind="stable")
    t_fix, north, east, hacc, course = (a[order] for a in (t_fix, north, east, hacc, course))
    index = np.searchsorted(t_fix, times, side="right") - 1
    keep = index >= 0
    index = index[keep]
    heading = np.where(np.isnan(course[index]), 0.0, course[index]) % (2.0 * math.pi)
    return TrackPoints(
        time_s=times[keep],
        north_m=north[index],
        east_m=east[index],
        heading_rad=heading,
        accuracy_m=CIRCLE95_PER_SIGMA * hacc[index],
    )


def open_loop_pdr(
    uplinks: Sequence[Uplink], frame: LocalFrame, k: float = THESIS_K
) -> TrackPoints:
    """Dead reckoning from the first fix with a course; K fixed, no bias; never corrected.

    One point per step (and per standing segment) after that fix. Each step moves
    ``k * A^(1/4)`` along the heading at the middle of the step (half of the step's heading
    increment before, half after); segments without steps only turn. Accuracy is NaN: open-loop
    PDR has no error model.
    """
    t_fix, north, east, _hacc, course = _fixes(uplinks, frame)
    with_course = np.flatnonzero(~np.isnan(course))
    if with_course.size == 0:
        return TrackPoints.empty()
    first = int(with_course[0])
    steps = expand_steps(uplinks)
    after = steps.time_s > t_fix[first]
    dpsi = np.radians(steps.dheading_deg[after])
    psi_end = course[first] + np.cumsum(dpsi)
    psi_mid = psi_end - 0.5 * dpsi
    length = k * steps.amplitude_ms2[after] ** 0.25
    return TrackPoints(
        time_s=steps.time_s[after],
        north_m=north[first] + np.cumsum(length * np.cos(psi_mid)),
        east_m=east[first] + np.cumsum(length * np.sin(psi_mid)),
        heading_rad=psi_end % (2.0 * math.pi),
        accuracy_m=np.full(int(after.sum()), math.nan),
    )


def thesis_filter(
    uplinks: Sequence[Uplink], frame: LocalFrame, config: FilterConfig | None = None
) -> TrackPoints:
    """The EKF as the thesis ran it: each fix applied at the last step before it, no smoother."""
    thesis = replace(config or FilterConfig(), apply_fix_at_own_time=False)
    return BadgeFilter(thesis).process_many(uplinks, frame).points


@dataclass(frozen=True, slots=True)
class FilterRun:
    points: TrackPoints
    step_constant_before: FloatArray  # K - dK in effect when each uplink arrived (NaN: not init.)
    summary: dict[str, float | int | bool | None]


def run_filter(
    uplinks: Sequence[Uplink], frame: LocalFrame, config: FilterConfig | None = None
) -> FilterRun:
    """Process uplink by uplink, recording the filter's step constant before each one."""
    badge = BadgeFilter(config)
    parts: list[TrackPoints] = []
    k_before = np.full(len(uplinks), math.nan)
    for i, uplink in enumerate(uplinks):
        if badge.initialised:
            k_before[i] = badge.config.k_nominal - float(badge.x[4])
        parts.append(badge.process(uplink, frame).points)
    return FilterRun(TrackPoints.concat(parts), k_before, badge.summary())


def filter_walked_distance_m(
    uplinks: Sequence[Uplink], step_constant: FloatArray, start_s: float, end_s: float
) -> float:
    """Distance the filter attributes to the steps ending within (start_s, end_s]:
    sum of ``K_est * A^(1/4)`` over those steps, K_est the filter's step constant when the
    step's uplink arrived (the filter's real-time step length)."""
    total = 0.0
    for uplink, k in zip(uplinks, step_constant):
        start = float(uplink.t0)
        for seg in uplink.segments:
            if seg.steps:
                times = start + np.arange(1, seg.steps + 1) * seg.duration_s / seg.steps
                inside = int(((times > start_s) & (times <= end_s)).sum())
                if inside:
                    if math.isnan(k):
                        return math.nan
                    total += inside * k * seg.amplitude_ms2**0.25
            start += seg.duration_s
    return total


def track_length_m(points: TrackPoints, start_s: float, end_s: float) -> float:
    """Length of the polyline through the points with start_s < time <= end_s (each joined to
    its predecessor, so a block's first step counts): the walked distance a stored track shows."""
    inside = np.flatnonzero((points.time_s > start_s) & (points.time_s <= end_s))
    inside = inside[inside > 0]
    if inside.size == 0:
        return 0.0
    dn = points.north_m[inside] - points.north_m[inside - 1]
    de = points.east_m[inside] - points.east_m[inside - 1]
    return float(np.hypot(dn, de).sum())
