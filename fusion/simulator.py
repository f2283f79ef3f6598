"""Ground-truth walks and emulated Smart Badge sensing, deterministic from a seed.

A :class:`Scenario` describes *what* happens (a waypoint path with stops, step styles over time,
the GNSS and uplink schedules); :func:`simulate` draws a wearer and the sensor errors from
``numpy.random.Generator(PCG64(seed))`` and returns the uplinks the badge would send
(``fusion.uplink`` records, already quantised to protocol v1's resolution and ranges, so
``ingest.codec.encode_uplink`` turns every one into valid bytes and decoding gives back an equal
record) together with the ground truth.

Badge model (``/work/shared/protocol/badge-uplink-v1.md``, details in ``docs/simulator.md``):

- The badge clock ticks at 0.1 s (the protocol's duration resolution). A step is detected at the
  first tick at or after its end; segment boundaries are ticks, so the quantised durations of the
  segments of one uplink add up exactly.
- Segments close when the raw gyro integral since the segment start reaches +-15 deg (checked at
  every tick, so standing segments close on gyro bias alone), at 255 steps, when the wearer starts
  or stops walking, and at every uplink.
- Uplinks are sent on whole seconds: on the uplink schedule and, because the protocol carries one
  fix per uplink, at the first whole second at or after every GNSS attempt. When the closed
  segments do not fit one 51-byte payload (6 + 7*n_seg + 17*G + 3*S <= 51), several uplinks go
  out back to back; each later one has ``t0 = floor(start of its first segment)`` and that
  segment's duration counts from ``t0`` (the protocol's rule), so it overlaps the previous uplink
  by less than a second, which the backend treats as continuity.

Truth: the wearer steers towards the next waypoint (turn rate limited per step); every step has
a true length ``K_style * A^(1/4) * (1 + 4 % noise)`` along the badge heading plus a 2 deg sway.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from numpy.random import PCG64, Generator

from fusion.geodesy import LocalFrame
from fusion.uplink import Fix, Segment, Status, Uplink

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

TICKS_PER_S = 10  # protocol duration resolution 0.1 s
MAX_PAYLOAD_BYTES = 51  # EU868 DR0-DR2
HEADER_BYTES = 6
SEGMENT_BYTES = 7
FIX_BYTES = 17
STATUS_BYTES = 3
SEGMENT_HEADING_LIMIT_DEG = 15.0
SEGMENT_MAX_STEPS = 255
SEGMENT_MAX_TICKS = 65535
FIRMWARE_VERSION = 3


# --------------------------------------------------------------------------------------------
# Scenario description
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StepStyle:
    """A way of walking. ``k`` is the thesis' best Weinberg constant for the style (FUSION.md)."""

    name: str
    k: float
    frequency_hz: float
    length_m: float  # nominal step length at K = ``k``; fixes the nominal amplitude

    @property
    def amplitude_ms2(self) -> float:
        """Nominal vertical acceleration peak-to-peak A with d = k * A^(1/4)."""
        return (self.length_m / self.k) ** 4


STEP_STYLES: dict[str, StepStyle] = {
    "short": StepStyle("short", k=0.45, frequency_hz=2.0, length_m=0.56),
    "medium": StepStyle("medium", k=0.49, frequency_hz=1.9, length_m=0.69),
    "long": StepStyle("long", k=0.56, frequency_hz=1.75, length_m=0.84),
}
STYLE_NAMES: tuple[str, ...] = ("short", "medium", "long")


@dataclass(frozen=True, slots=True)
class Walk:
    """Walk to a waypoint (local NED metres of the simulation's frame)."""

    north_m: float
    east_m: float


@dataclass(frozen=True, slots=True)
class Stand:
    """Stand still for a while (badge heading unchanged)."""

    duration_s: float


Leg = Walk | Stand


@dataclass(frozen=True, slots=True)
class Phase:
    """``interval_s`` applies from the previous phase's ``until_s`` (or 0) up to ``until_s``."""

    until_s: float
    interval_s: float


@dataclass(frozen=True, slots=True)
class StylePhase:
    """The wearer walks in ``style`` from the previous phase's ``until_s`` (or 0) to ``until_s``."""

    until_s: float
    style: str


@dataclass(frozen=True, slots=True)
class SensorModel:
    """Error magnitudes; the defaults are the issue's minimum ("at least as large as")."""

    gyro_bias_min_deg_s: float = 0.2  # turn-on bias |b|, uniform between min and max, either sign
    gyro_bias_max_deg_s: float = 0.8
    gyro_bias_drift_deg_s_per_sqrt_s: float = 0.0003  # slow random walk: 0.018 deg/s per sqrt(h)
    # Gyro white noise as angle random walk: 0.05 deg per step at 2 steps/s (and while standing).
    gyro_arw_deg_per_sqrt_s: float = 0.05 * math.sqrt(2.0)
    sway_sigma_deg: float = 2.0  # walking direction vs badge heading, per step, not accumulating
    step_length_sigma: float = 0.04  # relative, step to step, not explained by the amplitude
    amplitude_variation_sigma: float = 0.08  # natural log-amplitude scatter (explains length)
    amplitude_noise_sigma: float = 0.05  # relative measurement noise of the amplitude
    step_period_sigma: float = 0.03  # relative scatter of the step period
    missed_step_rate: float = 0.01
    extra_step_rate: float = 0.01
    wearer_k_min: float = 0.44
    wearer_k_max: float = 0.58
    hacc_min_m: float = 2.0  # reported hacc, uniform; also the true per-axis error sigma
    hacc_max_m: float = 5.0
    course_sigma_deg: float = 4.0
    course_min_speed_m_s: float = 0.3  # slower than this over the last second: no course
    outlier_rate: float = 0.02
    outlier_min_m: float = 20.0
    outlier_max_m: float = 50.0
    fix_failure_rate: float = 0.03
    tracking_ttff_max_s: float = 0.9  # fix latency when the receiver stays on (interval <= 5 s)
    duty_ttff_min_s: float = 1.0  # hot start after a duty-cycled sleep
    duty_ttff_max_s: float = 6.0
    alt_sigma_m: float = 4.0
    battery_drain_pct_per_h_min: float = 1.0
    battery_drain_pct_per_h_max: float = 3.0


@dataclass(frozen=True, slots=True)
class Scenario:
    """What happens during a simulated walk (times relative to the walk start, in seconds)."""

    name: str
    duration_s: float
    start_north_m: float
    start_east_m: float
    legs: tuple[Leg, ...]
    fix_schedule: tuple[Phase, ...]
    uplink_schedule: tuple[Phase, ...]
    styles: tuple[StylePhase, ...] = ()  # empty: one style for the whole walk, see ``style``
    style: str | None = None  # with empty ``styles``: this style, None = STYLE_NAMES[seed % 3]
    repeat_legs: bool = False  # start over with the first leg when the legs run out
    status_interval_s: float = 600.0
    panic_at_s: tuple[float, ...] = ()
    sensors: SensorModel = field(default_factory=SensorModel)
    max_turn_deg_per_step: float = 35.0
    # The wearer's body while standing (a chest badge's gyro sees it): a share of the stops
    # include a turn in place (to face a shelf, a colleague), spread over a few seconds, and the
    # trunk sways a little all the time around the stance heading (not accumulating). Behaviour,
    # not a sensor error: it is what a zero-angular-rate update of the filter must survive.
    stand_turn_probability: float = 0.5
    stand_turn_min_deg: float = 10.0
    stand_turn_max_deg: float = 180.0
    stand_turn_min_s: float = 2.0
    stand_turn_max_s: float = 6.0
    stand_sway_sigma_deg: float = 1.5  # offset from the stance heading, redrawn every 2-5 s

    def __post_init__(self) -> None:
        if self.duration_s <= 0.0:
            raise ValueError("duration_s must be positive")
        for phase in self.styles:
            if phase.style not in STEP_STYLES:
                raise ValueError(f"unknown step style {phase.style!r}")
        if self.style is not None and self.style not in STEP_STYLES:
            raise ValueError(f"unknown step style {self.style!r}")
        if not self.legs:
            raise ValueError("a scenario needs at least one leg")
        if not 0.0 <= self.stand_turn_probability <= 1.0:
            raise ValueError("stand_turn_probability must be in [0, 1]")
        if not (0.0 <= self.stand_turn_min_deg <= self.stand_turn_max_deg
                and 0.0 < self.stand_turn_min_s <= self.stand_turn_max_s):
            raise ValueError("stand turn ranges must be non-negative and ordered")


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Wearer:
    """The randomly drawn person and badge of one simulated walk."""

    k_by_style: dict[str, float]  # true Weinberg K per style, within [0.44, 0.58]
    default_style: str
    frequency_scale: float
    gyro_bias0_deg_s: float  # turn-on bias
    battery0_pct: float
    battery_drain_pct_per_h: float


@dataclass(frozen=True, slots=True)
class Truth:
    """Dense ground truth (Unix seconds, local NED metres) and per-step truth.

    ``time_s`` holds the end of every true step and the start and end of every stand; between
    samples the wearer moves in a straight line, so linear interpolation is exact up to the
    within-step motion.
    """

    time_s: FloatArray
    north_m: FloatArray
    east_m: FloatArray
    heading_rad: FloatArray  # badge heading (azimuth, [0, 2pi)) at ``time_s``
    step_time_s: FloatArray  # end of each true step
    step_length_m: FloatArray
    step_k: FloatArray  # true K of the step's style
    step_style: npt.NDArray[np.int64]  # index into STYLE_NAMES
    step_amplitude_ms2: FloatArray  # true amplitude of the step
    walking_intervals_s: tuple[tuple[float, float], ...]

    def position_at(self, times_s: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """True (north, east) at the given Unix times, by linear interpolation (clamped)."""
        t = np.asarray(times_s, dtype=np.float64)
        return np.interp(t, self.time_s, self.north_m), np.interp(t, self.time_s, self.east_m)

    def walked_distance_m(self, start_s: float, end_s: float) -> float:
        """Sum of the true lengths of the steps ending within (start_s, end_s]."""
        mask = (self.step_time_s > start_s) & (self.step_time_s <= end_s)
        return float(self.step_length_m[mask].sum())

    def style_at(self, times_s: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Style index (STYLE_NAMES) of the step in progress at each time (nearest later step)."""
        t = np.asarray(times_s, dtype=np.float64)
        index = np.searchsorted(self.step_time_s, t, side="left")
        index = np.clip(index, 0, max(len(self.step_time_s) - 1, 0))
        return self.step_style[index]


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


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _quantise(value: float, scale: int) -> float:
    """Protocol fixed point: the double ``ingest.codec`` decodes (``raw / scale``)."""
    return round(value * scale) / scale


def _wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _schedule_times(phases: Sequence[Phase], duration_s: float) -> list[float]:
    """Times k*interval after each phase's start, within the phase and (0, duration]."""
    times: list[float] = []
    start = 0.0
    for phase in phases:
        end = min(phase.until_s, duration_s)
        if phase.interval_s <= 0.0:
            raise ValueError("schedule intervals must be positive")
        k = 1
        while start + k * phase.interval_s <= end + 1e-9:
            times.append(start + k * phase.interval_s)
            k += 1
        start = phase.until_s
        if start >= duration_s:
            break
    return times


def _interval_at(phases: Sequence[Phase], t_s: float) -> float:
    for phase in phases:
        if t_s <= phase.until_s + 1e-9:
            return phase.interval_s
    return phases[-1].interval_s


def _payload_bytes(n_segments: int, fix: bool, status: bool) -> int:
    return HEADER_BYTES + SEGMENT_BYTES * n_segments + FIX_BYTES * fix + STATUS_BYTES * status


# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _TrueWalk:
    time: list[float]
    north: list[float]
    east: list[float]
    heading: list[float]
    step_time: list[float]
    step_start: list[float]
    step_length: list[float]
    step_k: list[float]
    step_style: list[int]
    step_amplitude: list[float]
    step_dheading: list[float]  # badge heading change during the step (rad)
    walking: list[tuple[float, float]]
    rotations: list[tuple[float, float, float]]  # in place while standing: start, end, rad


def _draw_wearer(scenario: Scenario, seed: int, rng: Generator) -> Wearer:
    s = scenario.sensors
    # One scale per wearer applied to the thesis' per-style K, limited so every K is in range.
    low = max(s.wearer_k_min / min(st.k for st in STEP_STYLES.values()), 0.0)
    high = s.wearer_k_max / max(st.k for st in STEP_STYLES.values())
    scale = float(rng.uniform(low, high))
    k_by_style = {name: STEP_STYLES[name].k * scale for name in STYLE_NAMES}
    default_style = scenario.style or STYLE_NAMES[seed % len(STYLE_NAMES)]
    bias = float(rng.uniform(s.gyro_bias_min_deg_s, s.gyro_bias_max_deg_s))
    bias *= 1.0 if rng.random() < 0.5 else -1.0
    return Wearer(
        k_by_style=k_by_style,
        default_style=default_style,
        frequency_scale=float(rng.uniform(0.96, 1.04)),
        gyro_bias0_deg_s=bias,
        battery0_pct=float(rng.uniform(60.0, 100.0)),
        battery_drain_pct_per_h=float(
            rng.uniform(s.battery_drain_pct_per_h_min, s.battery_drain_pct_per_h_max)
        ),
    )


def _legs(scenario: Scenario) -> Iterator[Leg]:
    while True:
        yield from scenario.legs
        if not scenario.repeat_legs:
            return


def _style_lookup(scenario: Scenario, wearer: Wearer) -> Callable[[float], str]:
    """Step style at a walk time: the first StylePhase with ``t_s < until_s`` (else the last)."""
    if not scenario.styles:
        return lambda _t_s: wearer.default_style
    bounds = [phase.until_s for phase in scenario.styles]
    names = [phase.style for phase in scenario.styles]
    last = len(names) - 1
    return lambda t_s: names[min(bisect.bisect_right(bounds, t_s), last)]


def _walk_truth(
    scenario: Scenario, wearer: Wearer, rng: Generator, stand_rng: Generator
) -> _TrueWalk:
    """Steer the wearer along the legs, one true step at a time (``stand_rng``: the body's
    rotations while standing, a stream of their own so the walking draws do not depend on them)."""
    s = scenario.sensors
    deg = math.pi / 180.0
    max_turn = scenario.max_turn_deg_per_step * deg
    n, e, t = scenario.start_north_m, scenario.start_east_m, 0.0
    first_walk = next((leg for leg in scenario.legs if isinstance(leg, Walk)), None)
    psi = 0.0 if first_walk is None else math.atan2(first_walk.east_m - e, first_walk.north_m - n)
    out = _TrueWalk([t], [n], [e], [psi % (2 * math.pi)], [], [], [], [], [], [], [], [], [])
    walk_start: float | None = None
    duration = scenario.duration_s
    style_at = _style_lookup(scenario, wearer)

    def stop_walking() -> None:
        nonlocal walk_start
        if walk_start is not None:
            out.walking.append((walk_start, t))
            walk_start = None

    finished = False
    legs_without_progress = 0
    for leg in _legs(scenario):
        if finished or t >= duration:
            break
        t_before = t
        if isinstance(leg, Stand):
            stop_walking()
            t_end = min(t + leg.duration_s, duration)
            first_rotation = len(out.rotations)
            psi_start = psi
            psi = _stand_rotations(scenario, t, t_end, psi, out.rotations, stand_rng)
            # Heading samples at every rotation start and end (piecewise linear between them).
            added = out.rotations[first_rotation:]
            for knot in sorted({k for a, b, _ in added for k in (a, b)}):
                out.time.append(knot)
                out.north.append(n)
                out.east.append(e)
                heading = psi_start + sum(
                    angle * min(max((knot - a) / (b - a), 0.0), 1.0) for a, b, angle in added
                )
                out.heading.append(heading % (2 * math.pi))
            t = t_end
            out.time.append(t)
            out.north.append(n)
            out.east.append(e)
            out.heading.append(psi % (2 * math.pi))
        else:
            while True:
                style = STEP_STYLES[style_at(t)]
                remaining = math.hypot(leg.north_m - n, leg.east_m - e)
                # Arrived when the next step would reach the waypoint: no overshoot, no circling.
                if remaining < 0.8 * style.length_m:
                    break
                period = (1.0 + s.step_period_sigma * rng.standard_normal()) / (
                    style.frequency_hz * wearer.frequency_scale
                )
                if t + period > duration:
                    finished = True
                    break
                desired = math.atan2(leg.east_m - e, leg.north_m - n)
                turn = min(max(_wrap_pi(desired - psi), -max_turn), max_turn)
                psi += turn
                amplitude = style.amplitude_ms2 * math.exp(
                    s.amplitude_variation_sigma * rng.standard_normal()
                )
                k = wearer.k_by_style[style.name]
                length = k * amplitude**0.25 * (1.0 + s.step_length_sigma * rng.standard_normal())
                # The body turns during the step (the gyro sees the turn spread over it), so the
                # step goes along the mid-step heading, plus the sway.
                direction = psi - 0.5 * turn + s.sway_sigma_deg * deg * rng.standard_normal()
                if walk_start is None:
                    walk_start = t
                out.step_start.append(t)
                t += period
                n += length * math.cos(direction)
                e += length * math.sin(direction)
                out.time.append(t)
                out.north.append(n)
                out.east.append(e)
                out.heading.append(psi % (2 * math.pi))
                out.step_time.append(t)
                out.step_length.append(length)
                out.step_k.append(k)
                out.step_style.append(STYLE_NAMES.index(style.name))
                out.step_amplitude.append(amplitude)
                out.step_dheading.append(turn)
        legs_without_progress = legs_without_progress + 1 if t == t_before else 0
        if legs_without_progress > len(scenario.legs):
            break  # a repeated loop that never moves: stand until the end
    stop_walking()
    if t < duration:  # legs ran out: stand until the end
        t = duration
        out.time.append(t)
        out.north.append(n)
        out.east.append(e)
        out.heading.append(psi % (2 * math.pi))
    return out


def _stand_rotations(
    scenario: Scenario,
    start_s: float,
    end_s: float,
    psi_rad: float,
    rotations: list[tuple[float, float, float]],
    rng: Generator,
) -> float:
    """Body rotation in place during a stand from ``start_s`` to ``end_s``: appends the
    rotations (start, end, angle rad) the gyro will see and returns the heading at the end.

    Sway: the trunk's offset from the stance heading is redrawn from N(0, sway sigma) every
    2-5 s and reached over 1 s (so it never accumulates). Turn: with ``stand_turn_probability``
    one turn of 10-180 deg (either sign) over 2-6 s at a random time of the stand.
    """
    deg = math.pi / 180.0
    duration = end_s - start_s
    if duration <= 0.0:
        return psi_rad
    offset = 0.0
    t = start_s
    while True:
        t += float(rng.uniform(2.0, 5.0))
        if t + 1.0 > end_s:
            break
        target = scenario.stand_sway_sigma_deg * deg * float(rng.standard_normal())
        rotations.append((t, t + 1.0, target - offset))
        offset = target
        t += 1.0
    turn = 0.0
    if rng.random() < scenario.stand_turn_probability:
        turn_s = min(float(rng.uniform(scenario.stand_turn_min_s, scenario.stand_turn_max_s)),
                     duration)
        turn = float(rng.uniform(scenario.stand_turn_min_deg, scenario.stand_turn_max_deg)) * deg
        turn *= 1.0 if rng.random() < 0.5 else -1.0
        begin = start_s + float(rng.uniform(0.0, duration - turn_s))
        rotations.append((begin, begin + turn_s, turn))
    return psi_rad + turn + offset


# --------------------------------------------------------------------------------------------
# Badge sensing
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _ClosedSegment:
    start_tick: int
    end_tick: int
    steps: int
    amplitude_sum: float
    dheading_deg: float


def _ceil_tick(t_s: float) -> int:
    return int(math.ceil(t_s * TICKS_PER_S - 1e-6))


def _detected_steps(
    walk: _TrueWalk, scenario: Scenario, rng: Generator
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """Ticks and measured amplitudes of the steps the badge detects (missed and extra steps)."""
    s = scenario.sensors
    ticks: list[int] = []
    amplitudes: list[float] = []
    previous_tick = -1
    for i, t_end in enumerate(walk.step_time):
        tick = _ceil_tick(t_end)
        if rng.random() < s.extra_step_rate:
            # A spurious peak halfway through the step, with a plausible amplitude.
            extra_tick = _ceil_tick(0.5 * (walk.step_start[i] + t_end))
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


def _gyro_angle(
    walk: _TrueWalk, wearer: Wearer, scenario: Scenario, n_ticks: int, rng: Generator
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
        first, last = _ceil_tick(t_start), min(_ceil_tick(t_end), n_ticks)
        if turn_rad == 0.0 or last <= first:
            continue
        per_tick = math.degrees(turn_rad) / (last - first)
        rate_change[first + 1] += per_tick
        rate_change[last + 1] -= per_tick
    return theta + np.cumsum(np.cumsum(rate_change)[: n_ticks + 1])


def _segments(
    theta_deg: FloatArray,
    step_ticks: npt.NDArray[np.int64],
    amplitudes: FloatArray,
    forced_ticks: Sequence[int],
) -> list[_ClosedSegment]:
    """Apply the protocol's segment-closing rules between the forced boundaries."""
    segments: list[_ClosedSegment] = []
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
                _ClosedSegment(
                    start_tick=start,
                    end_tick=end,
                    steps=last - first,
                    amplitude_sum=float(cumulative_amplitude[last] - cumulative_amplitude[first]),
                    dheading_deg=float(theta_deg[end] - theta_deg[start]),
                )
            )
            start = end
    return segments


def _chunks(
    segments: list[_ClosedSegment], fix_tick: int | None, want_status: bool
) -> list[tuple[list[_ClosedSegment], bool, bool]]:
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
    chunks: list[tuple[list[_ClosedSegment], bool, bool]] = []
    current: list[_ClosedSegment] = []
    current_fix = False
    for i, seg in enumerate(segments):
        seg_fix = i == fix_index
        if current and (
            _payload_bytes(len(current) + 1, current_fix or seg_fix, False) > MAX_PAYLOAD_BYTES
        ):
            chunks.append((current, current_fix, False))
            current, current_fix = [], False
        current.append(seg)
        current_fix = current_fix or seg_fix
    chunks.append((current, current_fix, False))
    if want_status:
        for index in range(len(chunks) - 1, -1, -1):
            segs, has_fix, _ = chunks[index]
            if _payload_bytes(len(segs), has_fix, True) <= MAX_PAYLOAD_BYTES:
                chunks[index] = (segs, has_fix, True)
                break
    return chunks


@dataclass(slots=True)
class _Attempt:
    tick: int
    failed: bool
    outlier: bool


def simulate(
    scenario: Scenario, seed: int, *, start_time_s: int, frame: LocalFrame
) -> SimulatedWalk:
    """Simulate one wearer walking ``scenario``; identical output for identical arguments."""
    rng = Generator(PCG64(seed))
    s = scenario.sensors
    wearer = _draw_wearer(scenario, seed, rng)
    walk = _walk_truth(scenario, wearer, rng, Generator(PCG64([seed, 0x57A2D])))
    n_ticks = int(math.ceil(scenario.duration_s - 1e-9)) * TICKS_PER_S  # ends on a whole second
    step_ticks, amplitudes = _detected_steps(walk, scenario, rng)
    theta = _gyro_angle(walk, wearer, scenario, n_ticks, rng)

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

    # GNSS attempts: scheduled time + time to fix, on the 0.1 s tick grid.
    attempts: list[_Attempt] = []
    for t_sched in _schedule_times(scenario.fix_schedule, scenario.duration_s):
        interval = _interval_at(scenario.fix_schedule, t_sched)
        if interval <= 5.0:
            ttff = rng.uniform(0.1, min(s.tracking_ttff_max_s, interval - 0.1))
        else:
            ttff = rng.uniform(s.duty_ttff_min_s, min(s.duty_ttff_max_s, interval - 1.0))
        tick = min(_ceil_tick(t_sched + ttff), n_ticks)
        failed = rng.random() < s.fix_failure_rate
        outlier = (not failed) and rng.random() < s.outlier_rate
        attempts.append(_Attempt(tick, failed, outlier))

    # Uplink slots: the schedule, every attempt's next whole second, and the end of the walk.
    slot_ticks = {
        _ceil_tick(t) // TICKS_PER_S * TICKS_PER_S
        for t in _schedule_times(scenario.uplink_schedule, scenario.duration_s)
    }
    slot_ticks.update(-(-a.tick // TICKS_PER_S) * TICKS_PER_S for a in attempts)
    slot_ticks.add(n_ticks // TICKS_PER_S * TICKS_PER_S)
    slots = sorted(tick for tick in slot_ticks if 0 < tick <= n_ticks)

    transitions = set()
    for a, b in walk.walking:
        transitions.add(_ceil_tick(a))
        transitions.add(_ceil_tick(b))
    forced = sorted({t for t in transitions if 0 < t < slots[-1]} | set(slots))
    segments = _segments(theta, step_ticks, amplitudes, forced)

    walking_ticks = [(_ceil_tick(a), _ceil_tick(b)) for a, b in walk.walking]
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
        slot_segments: list[_ClosedSegment] = []
        while seg_index < len(segments) and segments[seg_index].end_tick <= slot:
            slot_segments.append(segments[seg_index])
            seg_index += 1
        fix: tuple[int, Fix, FixTruth] | None = None
        while attempt_index < len(attempts) and attempts[attempt_index].tick <= slot:
            attempt = attempts[attempt_index]
            attempt_index += 1
            outcome = _gnss_fix(attempt, track, walking_ticks, start_time_s, frame, s, rng)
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
        chunks = _chunks(slot_segments, None if fix is None else fix[0], pending_status)
        for i, (segs, has_fix, has_status) in enumerate(chunks):
            t0_rel = segs[0].start_tick // TICKS_PER_S
            records: list[Segment] = []
            for j, seg in enumerate(segs):
                begin = t0_rel * TICKS_PER_S if j == 0 else seg.start_tick
                records.append(_segment_record(seg, seg.end_tick - begin))
            fix_record = None
            if has_fix and fix is not None:
                offset_ticks = fix[0] - t0_rel * TICKS_PER_S
                fix_record = _with_offset(fix[1], offset_ticks)
            status = None
            if has_status:
                status = _status(wearer, slot / TICKS_PER_S)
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


def _segment_record(seg: _ClosedSegment, duration_ticks: int) -> Segment:
    if not 1 <= duration_ticks <= SEGMENT_MAX_TICKS:
        raise AssertionError(f"segment duration {duration_ticks} ticks out of protocol range")
    amplitude = _quantise(seg.amplitude_sum / seg.steps, 100) if seg.steps else 0.0
    dheading = _quantise(seg.dheading_deg, 100)
    if not -327.68 <= dheading <= 327.67:
        raise AssertionError(f"segment heading increment {dheading} deg overflows i16")
    return Segment(
        steps=seg.steps,
        duration_s=duration_ticks / TICKS_PER_S,
        amplitude_ms2=min(amplitude, 655.35),
        dheading_deg=dheading,
    )


def _with_offset(fix: Fix, offset_ticks: int) -> Fix:
    return Fix(
        offset_s=offset_ticks / TICKS_PER_S,
        lat=fix.lat,
        lon=fix.lon,
        alt_m=fix.alt_m,
        hacc_m=fix.hacc_m,
        course_deg=fix.course_deg,
        cacc_deg=fix.cacc_deg,
    )


def _status(wearer: Wearer, t_s: float) -> Status:
    battery = wearer.battery0_pct - wearer.battery_drain_pct_per_h * t_s / 3600.0
    return Status(
        battery_pct=int(min(max(round(battery), 0), 100)),
        firmware=FIRMWARE_VERSION,
        temperature_c=int(round(24.0 + 3.0 * math.sin(t_s / 1800.0))),
    )


def _gnss_fix(
    attempt: _Attempt,
    track: tuple[FloatArray, FloatArray, FloatArray],
    walking_ticks: Sequence[tuple[int, int]],
    start_time_s: int,
    frame: LocalFrame,
    s: SensorModel,
    rng: Generator,
) -> tuple[Fix | None, FixTruth]:
    """One GNSS attempt: the true position plus an error whose sigma is the reported hacc."""
    t = attempt.tick / TICKS_PER_S
    rel_time, north, east = track  # truth samples, time relative to the walk start
    true_n = float(np.interp(t, rel_time, north))
    true_e = float(np.interp(t, rel_time, east))
    hacc = _quantise(float(rng.uniform(s.hacc_min_m, s.hacc_max_m)), 100)
    err_n, err_e = hacc * rng.standard_normal(2)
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
        lat=_quantise(float(lat), 10_000_000),
        lon=_quantise(float(lon), 10_000_000),
        alt_m=alt,
        hacc_m=hacc,
        course_deg=course,
        cacc_deg=cacc,
    )
    return fix, FixTruth(
        start_time_s + t, False, attempt.outlier, true_n, true_e, float(err_n), float(err_e),
        hacc, course_error,
    )


# --------------------------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------------------------


def thesis_scenario(style: str | None = None) -> Scenario:
    """The thesis' 500 s walk with two 90 deg turns (FUSION.md).

    GNSS fixes and uplinks every second for 120 s (a private AU915 network has no duty-cycle
    limit), then uplinks every 30 s and a fix every 240 s (t = 360 s: one late correction). The
    walk goes 200 m north, 200 m east, then south until the end; the step style is ``style`` or,
    when None, STYLE_NAMES[seed % 3] so that 20 seeds cover all three styles.
    """
    return Scenario(
        name="thesis",
        duration_s=500.0,
        start_north_m=-100.0,
        start_east_m=-100.0,
        legs=(Walk(100.0, -100.0), Walk(100.0, 100.0), Walk(-400.0, 100.0)),
        fix_schedule=(Phase(120.0, 1.0), Phase(math.inf, 240.0)),
        uplink_schedule=(Phase(120.0, 1.0), Phase(math.inf, 30.0)),
        style=style,
    )


# A patrol loop through a logistics site (local metres, ~1.06 km): long aisles with 90 deg
# corners, one 45 deg diagonal, two stops (loading dock, a desk); ~17 minutes per loop.
_SHIFT_LOOP: tuple[Leg, ...] = (
    Walk(250.0, 0.0),
    Walk(250.0, 150.0),
    Stand(60.0),
    Walk(150.0, 250.0),
    Walk(0.0, 250.0),
    Walk(0.0, 120.0),
    Stand(120.0),
    Walk(-60.0, 120.0),
    Walk(-60.0, 0.0),
    Walk(0.0, 0.0),
)


def shift_scenario() -> Scenario:
    """A 60-minute shift: a patrol loop through a site, with stops, turns and style changes.

    Fixes every 5 s for the first 120 s, then every 240 s; uplinks every 5 s for the first 120 s,
    then every 30 s. Styles in 15-minute blocks: medium, short, medium, long.
    """
    return Scenario(
        name="shift",
        duration_s=3600.0,
        start_north_m=0.0,
        start_east_m=0.0,
        legs=_SHIFT_LOOP,
        repeat_legs=True,
        fix_schedule=(Phase(120.0, 5.0), Phase(math.inf, 240.0)),
        uplink_schedule=(Phase(120.0, 5.0), Phase(math.inf, 30.0)),
        styles=(
            StylePhase(900.0, "medium"),
            StylePhase(1800.0, "short"),
            StylePhase(2700.0, "medium"),
            StylePhase(math.inf, "long"),
        ),
    )


FLEET_FACILITY_HALF_SIZE_M = 150.0
FLEET_AISLE_SPACING_M = 20.0


def fleet_scenario(index: int, duration_s: float) -> Scenario:
    """Badge ``index`` of a fleet: a random walk along the aisles of a ~300 m facility.

    Deterministic from ``index``: waypoints on a 20 m aisle grid within +-150 m of the origin,
    reached along the aisles (north-south first, then east-west), a stop of 10-120 s at about a
    third of them, style blocks of 5-20 minutes. Uplink every 30 s; 1 Hz fixes for the first
    120 s (each sent at once, so uplinks are 1 Hz then too), then a fix every 240 s.
    """
    if duration_s <= 0.0:
        raise ValueError("duration_s must be positive")
    rng = Generator(PCG64([index, 0x5EED_F1EE]))
    grid = np.arange(
        -FLEET_FACILITY_HALF_SIZE_M, FLEET_FACILITY_HALF_SIZE_M + 1e-9, FLEET_AISLE_SPACING_M
    )
    n, e = float(rng.choice(grid)), float(rng.choice(grid))
    start = (n, e)
    legs: list[Leg] = []
    expected_s = 0.0
    while expected_s < duration_s + 60.0:
        target_n, target_e = float(rng.choice(grid)), float(rng.choice(grid))
        if target_n == n and target_e == e:
            continue
        if target_n != n:
            legs.append(Walk(target_n, e))
        if target_e != e:
            legs.append(Walk(target_n, target_e))
        expected_s += (abs(target_n - n) + abs(target_e - e)) / 1.3
        n, e = target_n, target_e
        if rng.random() < 0.35:
            stand = float(rng.uniform(10.0, 120.0))
            legs.append(Stand(stand))
            expected_s += stand
    styles: list[StylePhase] = []
    t = 0.0
    while t < duration_s:
        t += float(rng.uniform(300.0, 1200.0))
        until = t if t < duration_s else math.inf
        styles.append(StylePhase(until, STYLE_NAMES[int(rng.integers(3))]))
    return Scenario(
        name=f"fleet-{index}",
        duration_s=float(duration_s),
        start_north_m=start[0],
        start_east_m=start[1],
        legs=tuple(legs),
        fix_schedule=(Phase(120.0, 1.0), Phase(math.inf, 240.0)),
        uplink_schedule=(Phase(math.inf, 30.0),),
        styles=tuple(styles),
    )


# --------------------------------------------------------------------------------------------
# GNSS attempts: fixes on a schedule and fixes on request, from the same draws


@dataclass(frozen=True, slots=True)
class GnssAttempts:
    """A walk simulated with a GNSS attempt in every uplink after its dense fix phase, and which
    of those attempts the scenario's own (sparse) schedule would make.

    Fixes on request (the backend's command 0x02) are then other attempts of the same walk: a
    run that keeps the scheduled ones and a run that also keeps requested ones see the same
    truth, the same sensor errors and the same GNSS errors, and differ only in the fixes the
    filter gets (bench/gnss_on_demand.py; the demo's badges answer requests the same way).
    """

    walk: SimulatedWalk
    dense_until_s: float  # unix time: every fix before it is the dense phase's, always kept
    scheduled: frozenset[int]  # indices of the uplinks whose attempt the sparse schedule makes

    def kept(self, index: int, requested: bool) -> Uplink:
        """Uplink ``index`` as the badge sends it: its attempt kept if dense, scheduled or
        ``requested``, else without a fix."""
        uplink = self.walk.uplinks[index]
        fix_s = uplink.fix_time_s
        if fix_s is None or fix_s < self.dense_until_s or index in self.scheduled or requested:
            return uplink
        return replace(uplink, fix=None)


def simulate_gnss_attempts(
    scenario: Scenario, seed: int, *, start_time_s: int, frame: LocalFrame
) -> GnssAttempts:
    """``scenario`` (a dense fix phase, then fixes every ``interval``) with an attempt in every
    uplink after the dense phase; the schedule keeps the first attempt at or after each of its
    fix times."""
    dense, *_, sparse = scenario.fix_schedule
    uplink_interval_s = scenario.uplink_schedule[-1].interval_s
    attempts = replace(scenario, fix_schedule=(dense, Phase(math.inf, uplink_interval_s)))
    walk = simulate(attempts, seed, start_time_s=start_time_s, frame=frame)
    dense_until_s = start_time_s + dense.until_s
    scheduled: set[int] = set()
    due_s = dense_until_s + sparse.interval_s
    for index, uplink in enumerate(walk.uplinks):
        fix_s = uplink.fix_time_s
        if fix_s is not None and fix_s >= due_s:
            scheduled.add(index)
            while due_s <= fix_s:
                due_s += sparse.interval_s
    return GnssAttempts(walk, dense_until_s, frozenset(scheduled))
