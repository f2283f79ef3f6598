"""A badge's downlink allowance: at most ``per_day`` downlinks in any 24 hours, paced.

The Things Network's fair-use policy allows 10 downlinks per device per day, and every downlink
also costs the gateway airtime it cannot spend listening. The hard rule is the rolling window:
never more than ``per_day`` in any 24 h. Within it the allowance is paced: a token bucket of
``burst`` tokens refilled at ``per_day`` per ``wear_day_s`` (the hours a badge is worn), so a
policy cannot spend a whole day's budget in the first hour and have nothing left when the wearer
changes what they do.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

DAY_S = 86400.0


@dataclass(frozen=True, slots=True)
class BudgetSettings:
    per_day: int = 10
    burst: float = 3.0
    wear_day_s: float = 8 * 3600.0

    def __post_init__(self) -> None:
        if self.per_day < 0 or self.burst < 0.0 or self.wear_day_s <= 0.0:
            raise ValueError("budget settings must be non-negative, wear_day_s positive")


class DownlinkBudget:
    """One badge's allowance; times are seconds on any monotonic clock (reception times)."""

    def __init__(self, settings: BudgetSettings, now_s: float) -> None:
        self.settings = settings
        self._tokens = min(settings.burst, float(settings.per_day))
        self._refilled_at_s = now_s
        self._sent_s: deque[float] = deque()

    def _refill(self, now_s: float) -> None:
        rate_per_s = self.settings.per_day / self.settings.wear_day_s
        self._tokens = min(self.settings.burst, self._tokens + rate_per_s * max(now_s - self._refilled_at_s, 0.0))
        self._refilled_at_s = max(now_s, self._refilled_at_s)
        while self._sent_s and self._sent_s[0] <= now_s - DAY_S:
            self._sent_s.popleft()

    def tokens(self, now_s: float) -> float:
        """Downlinks the pacing allows now (fractional: the next one is that far along)."""
        self._refill(now_s)
        if len(self._sent_s) >= self.settings.per_day:
            return 0.0
        return self._tokens

    def try_spend(self, now_s: float) -> bool:
        """Take one downlink if the window and the pacing allow it."""
        if self.tokens(now_s) < 1.0:
            return False
        self._tokens -= 1.0
        self._sent_s.append(now_s)
        return True

    def sent_in_last_day(self, now_s: float) -> int:
        self._refill(now_s)
        return len(self._sent_s)

    def state(self) -> dict[str, Any]:
        """What a restart needs (JSON-serialisable): tokens, their time, the day's downlinks."""
        return {"tokens": self._tokens, "refilled_at_s": self._refilled_at_s, "sent_s": list(self._sent_s)}

    @classmethod
    def restore(cls, settings: BudgetSettings, state: dict[str, Any]) -> DownlinkBudget:
        """The budget of :meth:`state`, under ``settings`` (a changed allowance applies at once:
        the tokens are capped by the new burst and the window by the new ``per_day``)."""
        budget = cls(settings, float(state["refilled_at_s"]))
        budget._tokens = min(float(state["tokens"]), settings.burst)
        budget._sent_s = deque(float(t) for t in state["sent_s"])
        return budget
