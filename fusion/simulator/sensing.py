"""The badge's own sensing (protocol v1): its 0.1 s clock, detected steps, the raw gyro angle,
the segment-closing rules and the packing of one uplink slot into payloads that fit.

- The badge clock ticks at 0.1 s (the protocol's duration resolution). A step is detected at the
  first tick at or after its end; segment boundaries are ticks, so the quantised durations of the
  segments of one uplink add up exactly.
- Segments close when the raw gyro integral since the segment start reaches +-15 deg (checked at
  every tick, so standing segments close on gyro bias alone), at 255 steps, when the wearer starts
  or stops walking, and at every uplink.
- When the closed segments do not fit one payload (``fusion.uplink.payload_size``), several
  uplinks go out back to back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.random import Generator

from fusion.simulator.scenario import STEP_STYLES, STYLE_NAMES, Scenario
from fusion.simulator.truth import TrueWalk, Wearer
from fusion.uplink import (
    DURATION_TICKS_PER_S,
    MAX_PAYLOAD_BYTES,
    SEGMENT_HEADING_LIMIT_DEG,
    SEGMENT_MAX_STEPS,
    SEGMENT_MAX_TICKS,
    Fix,
    Segment,
    Status,
    payload_size,
)

FloatArray = npt.NDArray[np.float64]

TICKS_PER_S = DURATION_TICKS_PER_S
FIRMWARE_VERSION = 3


def quantise(value: float, scale: int) -> float:
    """Protocol fixed point: the double ``ingest.codec`` decodes (``raw / scale``)."""
    return round(value * scale) / scale


@dataclass(slots=True)
class ClosedSegment:
    start_tick: int
    end_tick: int
    steps: int
    amplitude_sum: float
    dheading_deg: float


def ceil_tick(t_s: float) -> int:
    return int(math.ceil(t_s * TICKS_PER_S - 1e-6))


def detected_steps(
    walk: TrueWalk, scenario: Scenario, rng: Generator
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """Ticks and measured amplitudes of the steps the badge detects (missed and extra steps)."""
    s = scenario.sensors
    ticks: list[int] = []
    amplitudes: list[float] = []
    previous_tick = -1
    for i, t_end in enumerate(walk.step_time):
        tick = ceil_tick(t_end)
        if rng.random() < s.extra_step_rate:
            # A spurious peak halfway through the step, with a plausible amplitude.
            extra_tick = ceil_tick(0.5 * (walk.step_start[i] + t_end))
            if previous_tick < extra_tick < tick:
                style = STEP_STYLES[STYLE_NAMES[walk.step_style[i]]]
                ticks.append(extra_tick)
                amplitudes.append(style.amplitude_ms2 * float(rng.uniform(0.6, 1.2)))
                previous_tick = extra_tick
        missed = rng.random() < s.missed_step_rate
        measured = walk.step_amplitude[i] * (1.0 + s.amplitude_noise_sigma * rng.standard_normal())
        if not missed and tick > previous_tick:
            ticks.append(tick)
            amplitudes.append(max(measured, 0.0))
            previous_tick = tick
    return np.asarray(ticks, dtype=np.int64), np.asarray(amplitudes, dtype=np.float64)


def gyro_angle(
    walk: TrueWalk, wearer: Wearer, scenario: Scenario, n_ticks: int, rng: Generator
) -> FloatArray:
    """Raw integrated gyro angle (deg) at every tick: true heading changes + bias + noise."""
    s = scenario.sensors
    dt = 1.0 / TICKS_PER_S
    bias = wearer.gyro_bias0_deg_s + np.cumsum(
        s.gyro_bias_drift_deg_s_per_sqrt_s * math.sqrt(dt) * rng.standard_normal(n_ticks)
    )
    increments = bias * dt + s.gyro_arw_deg_per_sqrt_s * math.sqrt(dt) * rng.standard_normal(
        n_ticks
    )
    theta = np.zeros(n_ticks + 1)
    theta[1:] = np.cumsum(increments)
    # The body turns during the step, not at its end: spread each step's heading change evenly
    # over the ticks of the step, so the +-15 deg rule can close a segment in mid-turn. The same
    # for the in-place rotations while standing (sway, turns).
    rate_change = np.zeros(n_ticks + 2)
    turns = list(zip(walk.step_start, walk.step_time, walk.step_dheading)) + walk.rotations
    for t_start, t_end, turn_rad in turns:
        first, last = ceil_tick(t_start), min(ceil_tick(t_end), n_ticks)
        if turn_rad == 0.0 or last <= first:
            continue
        per_tick = math.degrees(turn_rad) / (last - first)
        rate_change[first + 1] += per_tick
        rate_change[last + 1] -= per_tick
    return theta + np.cumsum(np.cumsum(rate_change)[: n_ticks + 1])


def close_segments(
    theta_deg: FloatArray,
    step_ticks: npt.NDArray[np.int64],
    amplitudes: FloatArray,
    forced_ticks: Sequence[int],
) -> list[ClosedSegment]:
    """Apply the protocol's segment-closing rules between the forced boundaries."""
    segments: list[ClosedSegment] = []
    start = 0
    cumulative_amplitude = np.concatenate([[0.0], np.cumsum(amplitudes)])
    for boundary in forced_ticks:
        while start < boundary:
            end = boundary
            window = np.abs(theta_deg[start + 1 : boundary + 1] - theta_deg[start])
            crossing = np.flatnonzero(window >= SEGMENT_HEADING_LIMIT_DEG)
            if crossing.size:
                end = min(end, start + 1 + int(crossing[0]))
            first = int(np.searchsorted(step_ticks, start, side="right"))
            if first + SEGMENT_MAX_STEPS - 1 < len(step_ticks):
                end = min(end, int(step_ticks[first + SEGMENT_MAX_STEPS - 1]))
            end = min(end, start + SEGMENT_MAX_TICKS)
            last = int(np.searchsorted(step_ticks, end, side="right"))
            segments.append(
                ClosedSegment(
                    start_tick=start,
                    end_tick=end,
                    steps=last - first,
                    amplitude_sum=float(cumulative_amplitude[last] - cumulative_amplitude[first]),
                    dheading_deg=float(theta_deg[end] - theta_deg[start]),
                )
            )
            start = end
    return segments


def payload_chunks(
    segments: list[ClosedSegment], fix_tick: int | None, want_status: bool
) -> list[tuple[list[ClosedSegment], bool, bool]]:
    """Split one uplink slot's segments (at least one) into payloads of <= 51 bytes.

    The fix goes with the payload whose segments contain its time; the status with the last
    payload that has room (else it waits for the next slot). Returns (segments, has_fix, has_status).
    """
    if not segments:
        raise AssertionError("every uplink slot closes at least one segment")
    fix_index: int | None = None
    if fix_tick is not None:
        fix_index = len(segments) - 1
        for i, seg in enumerate(segments):
            if seg.start_tick < fix_tick <= seg.end_tick:
                fix_index = i
                break
    chunks: list[tuple[list[ClosedSegment], bool, bool]] = []
    current: list[ClosedSegment] = []
    current_fix = False
    for i, seg in enumerate(segments):
        seg_fix = i == fix_index
        if current and (
            payload_size(len(current) + 1, current_fix or seg_fix, False) > MAX_PAYLOAD_BYTES
        ):
            chunks.append((current, current_fix, False))
            current, current_fix = [], False
        current.append(seg)
        current_fix = current_fix or seg_fix
    chunks.append((current, current_fix, False))
    if want_status:
        for index in range(len(chunks) - 1, -1, -1):
            segs, has_fix, _ = chunks[index]
            if payload_size(len(segs), has_fix, True) <= MAX_PAYLOAD_BYTES:
                chunks[index] = (segs, has_fix, True)
                break
    return chunks


def segment_record(seg: ClosedSegment, duration_ticks: int) -> Segment:
    if not 1 <= duration_ticks <= SEGMENT_MAX_TICKS:
        raise AssertionError(f"segment duration {duration_ticks} ticks out of protocol range")
    amplitude = quantise(seg.amplitude_sum / seg.steps, 100) if seg.steps else 0.0
    dheading = quantise(seg.dheading_deg, 100)
    if not -327.68 <= dheading <= 327.67:
        raise AssertionError(f"segment heading increment {dheading} deg overflows i16")
    return Segment(
        steps=seg.steps,
        duration_s=duration_ticks / TICKS_PER_S,
        amplitude_ms2=min(amplitude, 655.35),
        dheading_deg=dheading,
    )


def with_offset(fix: Fix, offset_ticks: int) -> Fix:
    return Fix(
        offset_s=offset_ticks / TICKS_PER_S,
        lat=fix.lat,
        lon=fix.lon,
        alt_m=fix.alt_m,
        hacc_m=fix.hacc_m,
        course_deg=fix.course_deg,
        cacc_deg=fix.cacc_deg,
    )


def status_record(wearer: Wearer, t_s: float) -> Status:
    battery = wearer.battery0_pct - wearer.battery_drain_pct_per_h * t_s / 3600.0
    return Status(
        battery_pct=int(min(max(round(battery), 0), 100)),
        firmware=FIRMWARE_VERSION,
        temperature_c=int(round(24.0 + 3.0 * math.sin(t_s / 1800.0))),
    )
