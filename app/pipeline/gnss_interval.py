"""GNSS on demand by interval: the predicted-interval policy after each in-order uplink.

With ``BADGETRACK_GNSS_POLICY=interval`` the ingest runs ``fusion.gnss_policy.IntervalPolicy``
instead of the 0x02 rule (``app.pipeline.gnss_on_demand``): after an in-order uplink of a worn
badge it reads the filter's state after that uplink, updates the policy kept with the badge
(``badges.gnss_policy_state``, JSON, in the uplink's transaction) and may decide to set the
badge's GNSS interval with command 0x01, sent after the commit (``app.notify.dispatch``) and
received by the class A badge after its next uplink. The facility's ``accuracy_target_m`` and
``daily_downlink_budget`` apply as they are at each uplink. Never on a late uplink (its replay
says nothing about the badge now); a policy state that no longer loads (a changed format) is
started afresh rather than failing the ingest.
"""

from __future__ import annotations

import logging
from datetime import datetime
from typing import Any

from app.settings import Settings
from fusion.config import FilterConfig
from fusion.downlink_budget import BudgetSettings
from fusion.ekf import BadgeFilter
from fusion.gnss_policy import IntervalPolicy, PolicySettings
from fusion.uplink import Uplink

log = logging.getLogger(__name__)


def interval_step(
    settings: Settings, config: FilterConfig | None, *, state: dict[str, Any] | None, state_after: bytes,
    uplink: Uplink, target_m: float, daily_budget: int, received_at: datetime,
) -> tuple[int | None, dict[str, Any]]:
    """The 0x01 interval to send (None: none) and the policy's new state, after ``uplink``."""
    policy_settings = PolicySettings(target_m=target_m, budget=BudgetSettings(per_day=daily_budget))
    received_s = received_at.timestamp()
    policy = None
    if state is not None:
        try:
            policy = IntervalPolicy.restore(policy_settings, state, config)
        except (KeyError, TypeError, ValueError):
            log.warning("GNSS policy state did not load; starting afresh")
    if policy is None:
        policy = IntervalPolicy(policy_settings, settings.gnss_default_interval_s, received_s, config)
    filter_state = BadgeFilter.from_bytes(state_after, config)
    command = policy.after_uplink(segments=uplink.segments, end_s=uplink.end_s, fix_time_s=uplink.fix_time_s,
                                  filter_state=filter_state, received_s=received_s)
    return command, policy.state()
