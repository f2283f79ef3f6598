"""The muster board: each active badge of an evacuating facility as ``safe``, ``in_danger`` or
``unknown``, from its latest fused position.

* ``safe``: its newest 95 % circle lies inside a muster zone (the zone's signed depth at the
  centre is at least the radius, ``app.alerts.geometry.Polygon.depth_m``), so the wearer is at the
  assembly point whatever the position error. A wearer who walks out of it is in danger again: the
  board tells where people are, not where they once were.
* ``unknown``: no uplink since the evacuation started (the position predates the alarm), no
  position at all, or silent for longer than the facility's ``offline_timeout_s``.
* ``in_danger``: heard since the start, but not inside a muster zone.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from app.alerts.geometry import Polygon

SAFE = "safe"
IN_DANGER = "in_danger"
UNKNOWN = "unknown"
STATUSES = (IN_DANGER, UNKNOWN, SAFE)  # the board's order: the unaccounted first


@dataclass(frozen=True, slots=True)
class BadgeState:
    """What the board needs of a badge row."""

    dev_eui: str
    name: str
    last_heard_at: datetime | None  # network-server reception time of the newest uplink
    position_time: datetime | None
    lat: float | None
    lon: float | None
    accuracy_m: float | None


@dataclass(frozen=True, slots=True)
class MusterEntry:
    badge: str
    name: str
    status: str
    time: datetime | None
    lat: float | None
    lon: float | None
    accuracy_m: float | None
    age_s: float | None  # seconds since the newest uplink, at the board's instant


def status_of(state: BadgeState, *, started_at: datetime, now: datetime, offline_timeout_s: float,
              muster_zones: Sequence[Polygon]) -> str:
    if state.lat is None or state.lon is None or state.position_time is None or state.last_heard_at is None:
        return UNKNOWN
    if state.last_heard_at < started_at or (now - state.last_heard_at).total_seconds() > offline_timeout_s:
        return UNKNOWN
    radius_m = state.accuracy_m or 0.0
    lat, lon = np.array([state.lat]), np.array([state.lon])
    if any(float(zone.depth_m(lat, lon)[0]) >= radius_m for zone in muster_zones):
        return SAFE
    return IN_DANGER


def board(states: Iterable[BadgeState], *, started_at: datetime, now: datetime, offline_timeout_s: float,
          muster_zones: Sequence[Polygon]) -> list[MusterEntry]:
    """Every badge's entry, in board order."""
    entries = [
        MusterEntry(
            badge=state.dev_eui, name=state.name,
            status=status_of(state, started_at=started_at, now=now, offline_timeout_s=offline_timeout_s,
                             muster_zones=muster_zones),
            time=state.position_time, lat=state.lat, lon=state.lon, accuracy_m=state.accuracy_m,
            age_s=None if state.last_heard_at is None else max(0.0, (now - state.last_heard_at).total_seconds()),
        )
        for state in states
    ]
    return in_board_order(entries)


def in_board_order(entries: Iterable[MusterEntry]) -> list[MusterEntry]:
    """The unaccounted first (in danger, unknown, safe), then by DevEUI."""
    return sorted(entries, key=lambda entry: (STATUSES.index(entry.status), entry.badge))


def counts(entries: Iterable[MusterEntry]) -> dict[str, int]:
    totals = dict.fromkeys(STATUSES, 0)
    for entry in entries:
        totals[entry.status] += 1
    return totals
