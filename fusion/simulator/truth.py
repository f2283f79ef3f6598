"""Ground truth: the wearer drawn for a walk and the true steps along the scenario's legs.

The wearer steers towards the next waypoint (turn rate limited per step); every step has a true
length ``K_style * A^(1/4) * (1 + step scatter)`` along the mid-step badge heading plus a sway.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.random import Generator

from fusion.simulator.scenario import (
    STEP_STYLES,
    STYLE_NAMES,
    Leg,
    Scenario,
    Stand,
    Walk,
)

FloatArray = npt.NDArray[np.float64]


def wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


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


@dataclass(slots=True)
class TrueWalk:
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


def draw_wearer(scenario: Scenario, seed: int, rng: Generator) -> Wearer:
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


def walk_truth(
    scenario: Scenario, wearer: Wearer, rng: Generator, stand_rng: Generator
) -> TrueWalk:
    """Steer the wearer along the legs, one true step at a time (``stand_rng``: the body's
    rotations while standing, a stream of their own so the walking draws do not depend on them)."""
    s = scenario.sensors
    deg = math.pi / 180.0
    max_turn = scenario.max_turn_deg_per_step * deg
    n, e, t = scenario.start_north_m, scenario.start_east_m, 0.0
    first_walk = next((leg for leg in scenario.legs if isinstance(leg, Walk)), None)
    psi = 0.0 if first_walk is None else math.atan2(first_walk.east_m - e, first_walk.north_m - n)
    out = TrueWalk([t], [n], [e], [psi % (2 * math.pi)], [], [], [], [], [], [], [], [], [])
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
                turn = min(max(wrap_pi(desired - psi), -max_turn), max_turn)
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
