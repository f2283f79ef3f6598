"""One simulated walk: the ground truth, the badge's sensing and its receiver put together into
the uplinks the badge would send (``fusion.uplink`` records, quantised to protocol v1's resolution
and ranges, so ``ingest.codec.encode_uplink`` turns every one into valid bytes and decoding gives
back an equal record).

Uplinks are sent on whole seconds: on the uplink schedule and, because the protocol carries one
fix per uplink, at the first whole second at or after every GNSS attempt. When the closed
segments do not fit one payload, several uplinks go out back to back; each later one has
``t0 = floor(start of its first segment)`` and that segment's duration counts from ``t0`` (the
protocol's rule), so it overlaps the previous uplink by less than a second, which the backend
treats as continuity.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.random import PCG64, Generator

from fusion.geodesy import LocalFrame
from fusion.simulator.gnss import FixTruth, draw_attempts, gnss_fix
from fusion.simulator.scenario import Scenario, schedule_times
from fusion.simulator.sensing import (
    TICKS_PER_S,
    ClosedSegment,
    ceil_tick,
    close_segments,
    detected_steps,
    gyro_angle,
    payload_chunks,
    segment_record,
    status_record,
    with_offset,
)
from fusion.simulator.truth import Truth, Wearer, draw_wearer, walk_truth
from fusion.uplink import Fix, Segment, Uplink

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class SimulatedWalk:
    scenario: Scenario
    seed: int
    start_time_s: int
    frame: LocalFrame
    uplinks: list[Uplink]
    truth: Truth
    wearer: Wearer
    fixes: tuple[FixTruth, ...]


def simulate(
    scenario: Scenario, seed: int, *, start_time_s: int, frame: LocalFrame
) -> SimulatedWalk:
    """Simulate one wearer walking ``scenario``; identical output for identical arguments."""
    rng = Generator(PCG64(seed))
    s = scenario.sensors
    wearer = draw_wearer(scenario, seed, rng)
    walk = walk_truth(scenario, wearer, rng, Generator(PCG64([seed, 0x57A2D])))
    n_ticks = int(math.ceil(scenario.duration_s - 1e-9)) * TICKS_PER_S  # ends on a whole second
    step_ticks, amplitudes = detected_steps(walk, scenario, rng)
    theta = gyro_angle(walk, wearer, scenario, n_ticks, rng)

    truth = Truth(
        time_s=start_time_s + np.asarray(walk.time),
        north_m=np.asarray(walk.north),
        east_m=np.asarray(walk.east),
        heading_rad=np.asarray(walk.heading),
        step_time_s=start_time_s + np.asarray(walk.step_time),
        step_length_m=np.asarray(walk.step_length),
        step_k=np.asarray(walk.step_k),
        step_style=np.asarray(walk.step_style, dtype=np.int64),
        step_amplitude_ms2=np.asarray(walk.step_amplitude),
        walking_intervals_s=tuple((start_time_s + a, start_time_s + b) for a, b in walk.walking),
    )

    attempts = draw_attempts(scenario, n_ticks, rng)

    # Uplink slots: the schedule, every attempt's next whole second, and the end of the walk.
    slot_ticks = {
        ceil_tick(t) // TICKS_PER_S * TICKS_PER_S
        for t in schedule_times(scenario.uplink_schedule, scenario.duration_s)
    }
    slot_ticks.update(-(-a.tick // TICKS_PER_S) * TICKS_PER_S for a in attempts)
    slot_ticks.add(n_ticks // TICKS_PER_S * TICKS_PER_S)
    slots = sorted(tick for tick in slot_ticks if 0 < tick <= n_ticks)

    transitions = set()
    for a, b in walk.walking:
        transitions.add(ceil_tick(a))
        transitions.add(ceil_tick(b))
    forced = sorted({t for t in transitions if 0 < t < slots[-1]} | set(slots))
    segments = close_segments(theta, step_ticks, amplitudes, forced)

    walking_ticks = [(ceil_tick(a), ceil_tick(b)) for a, b in walk.walking]
    track = (np.asarray(walk.time), truth.north_m, truth.east_m)
    uplinks: list[Uplink] = []
    fix_truths: list[FixTruth] = []
    seg_index = 0
    attempt_index = 0
    status_due = 0.0  # first uplink carries a status (power-up)
    pending_status = False
    pending_failed = False
    panic_times = sorted(scenario.panic_at_s)
    panic_index = 0
    for slot in slots:
        slot_segments: list[ClosedSegment] = []
        while seg_index < len(segments) and segments[seg_index].end_tick <= slot:
            slot_segments.append(segments[seg_index])
            seg_index += 1
        fix: tuple[int, Fix, FixTruth] | None = None
        while attempt_index < len(attempts) and attempts[attempt_index].tick <= slot:
            attempt = attempts[attempt_index]
            attempt_index += 1
            outcome = gnss_fix(attempt, track, walking_ticks, start_time_s, frame, s, rng)
            fix_truths.append(outcome[1])
            if outcome[0] is None:
                pending_failed = True
            else:
                fix = (attempt.tick, outcome[0], outcome[1])  # a newer fix replaces an older one
        if slot / TICKS_PER_S >= status_due:
            pending_status = True
            status_due = slot / TICKS_PER_S + scenario.status_interval_s
        panic = False
        while panic_index < len(panic_times) and panic_times[panic_index] <= slot / TICKS_PER_S:
            panic = True
            panic_index += 1
        chunks = payload_chunks(slot_segments, None if fix is None else fix[0], pending_status)
        for i, (segs, has_fix, has_status) in enumerate(chunks):
            t0_rel = segs[0].start_tick // TICKS_PER_S
            records: list[Segment] = []
            for j, seg in enumerate(segs):
                begin = t0_rel * TICKS_PER_S if j == 0 else seg.start_tick
                records.append(segment_record(seg, seg.end_tick - begin))
            fix_record = None
            if has_fix and fix is not None:
                offset_ticks = fix[0] - t0_rel * TICKS_PER_S
                fix_record = with_offset(fix[1], offset_ticks)
            status = None
            if has_status:
                status = status_record(wearer, slot / TICKS_PER_S)
                pending_status = False
            uplinks.append(
                Uplink(
                    t0=start_time_s + t0_rel,
                    segments=tuple(records),
                    fix=fix_record,
                    status=status,
                    panic=panic and i == 0,
                    fix_failed=pending_failed and i == 0,
                )
            )
        pending_failed = False
    logger.debug(
        "simulated %s seed %d: %d uplinks, %d steps", scenario.name, seed, len(uplinks),
        len(walk.step_time),
    )
    return SimulatedWalk(
        scenario=scenario,
        seed=seed,
        start_time_s=start_time_s,
        frame=frame,
        uplinks=uplinks,
        truth=truth,
        wearer=wearer,
        fixes=tuple(fix_truths),
    )
