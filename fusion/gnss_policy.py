"""GNSS by prediction: set a badge's fix interval so that its 95 % radius meets the target.

The backend's 0x02 rule (GNSS on demand, docs/api.md) asks for one fix per downlink once the
radius has crossed the facility's target: every fix costs a downlink (The Things Network allows
10 a day), and arrives two uplinks after the crossing. This policy predicts the crossing instead
and sets the badge's own fix interval (protocol command 0x01): the fixes' spacing follows the
target and the wearer's walking, and they cost no downlink each:

- after every uplink, the walking seconds until the radius reaches the target come from the
  filter's covariance (``fusion.radius_growth``; the radius grows only while walking), and the
  wearer's recent walking share w (exponentially weighted over ``memory_s``) turns them into
  clock seconds: the radius is predicted to cross ``elapsed + walking_left / w`` after the fix;
- every fix cycle gives one crossing time: measured, when the filter's radius reaches the
  target before the next fix, else the last prediction before that fix. The wanted interval is
  their average in log over the last few cycles (``smoothing``), within ``[min_interval_s,
  max_interval_s]``: a steady interval, because with the error growing faster than linearly in
  the interval, a varying one costs accuracy at the same fixes/h;
- a downlink's expected gain is the share of the badge's GNSS cycle its interval wastes against
  the wanted one, ``1 - min(I_badge, I_wanted) / max(I_badge, I_wanted)`` (fixes taken before
  they were needed, or time spent above the target); one is spent when that gain clears a
  threshold that rises as the day's allowance runs low (``fusion.downlink_budget``: at most
  ``per_day`` in any 24 h, paced), so the last downlinks of a day go to the largest mismatches;
- after a downlink, none until the new interval has produced a fix (or ``hold_s`` passed).

Class A: a command decided after an uplink can only reach the badge in a receive window after
an uplink; the caller queues it for the badge's next one and the badge applies it from then
(its GNSS timer restarts at reception). The policy assumes it arrives.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from fusion.config import FilterConfig
from fusion.downlink_budget import BudgetSettings, DownlinkBudget
from fusion.radius_growth import walking_time_to_radius_s
from fusion.uplink import Segment

FloatArray = npt.NDArray[np.float64]
U16_MAX = 65535


@dataclass(frozen=True, slots=True)
class PolicySettings:
    target_m: float
    budget: BudgetSettings = BudgetSettings()
    min_interval_s: float = 60.0
    max_interval_s: float = 1800.0
    rounding_s: float = 10.0  # intervals sent in multiples of this (fewer needless changes)
    memory_s: float = 1800.0  # time constant of the walking share and speed
    min_walking_share: float = 0.05
    min_gain: float = 0.3  # a 10:7 mismatch, with a full allowance
    smoothing: float = 0.25  # weight of a new cycle's crossing in the log average
    hold_s: float = 1200.0
    default_speed_m_s: float = 1.3  # until the wearer has walked
    default_step_rate_hz: float = 1.9

    def __post_init__(self) -> None:
        if self.target_m <= 0.0:
            raise ValueError("target_m must be positive")
        if not 0.0 < self.min_interval_s <= self.max_interval_s <= U16_MAX:
            raise ValueError("intervals must satisfy 0 < min <= max <= 65535 s")


class FilterState(Protocol):
    """What the policy reads of a badge's filter (``fusion.ekf.BadgeFilter``)."""

    @property
    def x(self) -> FloatArray: ...

    @property
    def P(self) -> FloatArray: ...  # noqa: N802 - the covariance is P in every text


@dataclass(slots=True)
class _Walking:
    """Exponentially weighted sums over the recent segments."""

    total_s: float = 0.0
    walking_s: float = 0.0
    steps: float = 0.0
    distance_m: float = 0.0

    def add(self, segments: tuple[Segment, ...], k_m: float, memory_s: float) -> None:
        for segment in segments:
            decay = math.exp(-segment.duration_s / memory_s)
            self.total_s = self.total_s * decay + segment.duration_s
            self.walking_s *= decay
            self.steps *= decay
            self.distance_m *= decay
            if segment.steps:
                self.walking_s += segment.duration_s
                self.steps += segment.steps
                self.distance_m += segment.steps * k_m * segment.amplitude_ms2**0.25


class IntervalPolicy:
    """One badge's policy: call :meth:`after_uplink` after the filter processed each in-order
    uplink; it returns the interval to send (0x01) in the badge's next receive window, or None."""

    def __init__(self, settings: PolicySettings, badge_interval_s: float, now_s: float,
                 config: FilterConfig | None = None) -> None:
        self.settings = settings
        self.config = config if config is not None else FilterConfig()
        self.budget = DownlinkBudget(settings.budget, now_s)
        self.badge_interval_s = badge_interval_s
        self.wanted_interval_s: float | None = None
        self._walking = _Walking()
        self._last_fix_s: float | None = None
        self._crossed = False  # the radius reached the target in this fix cycle
        self._predicted_crossing_s = math.inf  # seconds after the last fix, as of the last uplink
        self._log_crossing: float | None = None
        self._sent_s: float | None = None
        self._fix_since_sent = True

    @property
    def predicted_crossing_s(self) -> float:
        """When the radius is predicted to reach the target, seconds after the last fix."""
        return self._predicted_crossing_s

    def state(self) -> dict[str, Any]:
        """What the next uplink's policy needs (JSON-serialisable): kept with the badge."""
        return {
            "badge_interval_s": self.badge_interval_s, "wanted_interval_s": self.wanted_interval_s,
            "walking": asdict(self._walking), "last_fix_s": self._last_fix_s, "crossed": self._crossed,
            "predicted_crossing_s": None if math.isinf(self._predicted_crossing_s) else self._predicted_crossing_s,
            "log_crossing": self._log_crossing, "sent_s": self._sent_s, "fix_since_sent": self._fix_since_sent,
            "budget": self.budget.state(),
        }

    @classmethod
    def restore(cls, settings: PolicySettings, state: dict[str, Any],
                config: FilterConfig | None = None) -> IntervalPolicy:
        """The policy of :meth:`state`, under ``settings`` (the facility's target and budget now)."""
        policy = cls(settings, float(state["badge_interval_s"]), float(state["budget"]["refilled_at_s"]), config)
        policy.budget = DownlinkBudget.restore(settings.budget, state["budget"])
        policy.wanted_interval_s = state["wanted_interval_s"]
        policy._walking = _Walking(**state["walking"])
        policy._last_fix_s = state["last_fix_s"]
        policy._crossed = bool(state["crossed"])
        predicted = state["predicted_crossing_s"]
        policy._predicted_crossing_s = math.inf if predicted is None else float(predicted)
        policy._log_crossing = state["log_crossing"]
        policy._sent_s = state["sent_s"]
        policy._fix_since_sent = bool(state["fix_since_sent"])
        return policy

    def walking_share(self) -> float:
        w = self._walking
        return max(w.walking_s / w.total_s if w.total_s > 0.0 else 1.0, self.settings.min_walking_share)

    def _speed_and_rate(self) -> tuple[float, float]:
        w = self._walking
        if w.walking_s < 10.0:
            return self.settings.default_speed_m_s, self.settings.default_step_rate_hz
        return w.distance_m / w.walking_s, w.steps / w.walking_s

    def after_uplink(
        self, *, segments: tuple[Segment, ...], end_s: float, fix_time_s: float | None,
        filter_state: FilterState, received_s: float,
    ) -> int | None:
        """``fix_time_s``: badge time of a fix this uplink carried and the filter applied;
        ``end_s``: badge time at the uplink's end; ``received_s``: reception time (budget)."""
        s = self.settings
        x = filter_state.x
        self._walking.add(segments, self.config.k_nominal - float(x[4]), s.memory_s)
        crossing_s: float | None = None  # this cycle's crossing, once known
        if fix_time_s is not None:
            if self._last_fix_s is not None and not self._crossed:
                crossing_s = self._predicted_crossing_s  # the cycle ended before the radius crossed
            self._last_fix_s = fix_time_s
            self._crossed = False
            if self._sent_s is not None and fix_time_s > self._sent_s:
                self._fix_since_sent = True
        if self._last_fix_s is None:
            return None
        elapsed_s = end_s - self._last_fix_s
        speed_m_s, step_rate_hz = self._speed_and_rate()
        walking_left_s = walking_time_to_radius_s(
            filter_state.P, float(x[2]), speed_m_s, step_rate_hz, s.target_m, self.config,
            horizon_s=s.max_interval_s,
        )
        if walking_left_s == 0.0 and not self._crossed:
            self._crossed = True
            crossing_s = elapsed_s  # measured: the filter's radius has just reached the target
        self._predicted_crossing_s = elapsed_s + walking_left_s / self.walking_share()
        if crossing_s is None:
            return None
        wanted = self._smoothed(crossing_s)
        held = not self._fix_since_sent and self._sent_s is not None and received_s - self._sent_s < s.hold_s
        if held or self.gain(wanted) < self.threshold(received_s):
            return None
        if not self.budget.try_spend(received_s):
            return None
        self.badge_interval_s = wanted
        self._sent_s = received_s
        self._fix_since_sent = False
        return int(wanted)

    def _smoothed(self, crossing_s: float) -> float:
        """The wanted interval: crossing times averaged in log over the last few cycles, rounded
        and within the limits."""
        s = self.settings
        crossing_s = min(max(crossing_s, s.min_interval_s), s.max_interval_s)
        if self._log_crossing is None:
            self._log_crossing = math.log(crossing_s)
        else:
            self._log_crossing += s.smoothing * (math.log(crossing_s) - self._log_crossing)
        wanted = s.rounding_s * round(math.exp(self._log_crossing) / s.rounding_s)
        self.wanted_interval_s = min(max(wanted, s.min_interval_s), s.max_interval_s)
        return self.wanted_interval_s

    def gain(self, wanted_s: float) -> float:
        """Share of the badge's GNSS cycle its present interval wastes against ``wanted_s``."""
        return 1.0 - min(self.badge_interval_s, wanted_s) / max(self.badge_interval_s, wanted_s)

    def threshold(self, now_s: float) -> float:
        """The gain a downlink must bring: ``min_gain`` with a full allowance, more as it runs
        low (inverse square root of the tokens left; infinite without one)."""
        tokens = self.budget.tokens(now_s)
        if tokens < 1.0:
            return math.inf
        burst = max(self.settings.budget.burst, 1.0)
        return self.settings.min_gain * math.sqrt(burst / min(tokens, burst))
