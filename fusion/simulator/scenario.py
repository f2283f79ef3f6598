"""What happens during a simulated walk: a waypoint path with stops, step styles over time,
the GNSS and uplink schedules and the sensors' error magnitudes (no randomness here)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from fusion.simulator.sensor_model import SensorModel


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


def schedule_times(phases: Sequence[Phase], duration_s: float) -> list[float]:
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


def interval_at(phases: Sequence[Phase], t_s: float) -> float:
    for phase in phases:
        if t_s <= phase.until_s + 1e-9:
            return phase.interval_s
    return phases[-1].interval_s
