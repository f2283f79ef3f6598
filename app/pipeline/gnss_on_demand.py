"""GNSS on demand: ask a badge for a fix once its dead reckoning has drifted too far.

GNSS is the badge's largest energy cost, so it stays off most of the time and the filter dead-
reckons; its 95 % radius says how far that may have drifted. When the radius of the badge's
newest point (after an in-order uplink) exceeds its facility's ``accuracy_target_m``, the badge
is sent protocol command 0x02, "take a GNSS fix now and send it with the next uplink": the
filter gets its correction when the position has become too uncertain for the facility, not
only on the badge's fixed GNSS schedule. A badge that has no position yet is asked too.

A class A badge receives a downlink after its next uplink and answers with the one after, so a
request takes about two uplink intervals; requests are at most one per
``BADGETRACK_FIX_REQUEST_INTERVAL_S`` (120 s) per badge (``badges.fix_requested_at``, reception
time), so a badge where GNSS cannot get a fix (indoors, under a crane) is not asked at every
uplink; a badge standing still is asked until a fix comes, then not again until it walks (one
fix is all a still wearer's position can get). Never for an inactive badge (not worn), never on a
late uplink (its replay says nothing about where the badge is now). The decision is taken in the
uplink's transaction and recorded with it; the downlink is sent after the commit, best effort.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Protocol

from app.db.models import Badge, Facility
from app.settings import Settings


class FixBadge(Protocol):
    """What the rule reads of the locked badge row: is it worn, when was it last asked, its
    facility's accuracy target."""

    @property
    def active(self) -> bool: ...
    @property
    def fix_requested_at(self) -> datetime | None: ...
    @property
    def accuracy_target_m(self) -> float: ...


# The columns behind FixBadge, read by the ingest's lock query.
FIX_BADGE_COLUMNS = (Badge.active, Badge.fix_requested_at, Facility.accuracy_target_m)


class FixOnDemand:
    """The rule with the deployment's settings: one per pipeline, called under the badge lock."""

    def __init__(self, settings: Settings) -> None:
        self._enabled = settings.fix_on_demand
        self._interval_s = settings.fix_request_interval_s

    def wants_fix(
        self, *, active: bool, target_m: float, newest_accuracy_m: float | None, walking: bool,
        last_request_at: datetime | None, last_fix_at: datetime | None, received_at: datetime,
    ) -> bool:
        """After an in-order uplink received at ``received_at``.

        ``newest_accuracy_m``: the 95 % radius of the badge's newest point after it (None: no
        position yet); ``walking``: the uplink counted steps; ``last_fix_at``: badge time of its
        newest fix, this uplink's included.
        """
        if not self._enabled or not active:
            return False
        if last_request_at is not None and (received_at - last_request_at).total_seconds() < self._interval_s:
            return False
        if not walking and last_request_at is not None and last_fix_at is not None and last_fix_at > last_request_at:
            # Standing still, and a fix came after the last request: a still wearer's position
            # only gets as good as one fix makes it (hacc 4 m alone is a 10 m circle), so asking
            # again would spend GNSS every interval for nothing. Walking resumes the requests.
            return False
        return newest_accuracy_m is None or not math.isfinite(newest_accuracy_m) or newest_accuracy_m > target_m
