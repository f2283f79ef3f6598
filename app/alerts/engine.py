"""The alert engine of the ingest pipeline: decides, inside the uplink's transaction, which
alerts an uplink raises, inserts them and updates the badge's alert state.

Runs in the pipeline's transaction, under the badge's row lock, after fusion: the alerts commit
with the uplink or not at all. A retried delivery is a duplicate (the pipeline stops before this
engine), so nothing is raised twice; a rolled-back transaction raises nothing.

**Geofences.** The badge's *new* points are evaluated: those later (badge time) than the
badge's newest point before this uplink. An in-order uplink's points all are; a late uplink
replayed into the past recomputes history but adds no newer point. The history it recomputes
is checked for complete excursions nobody was told of (its uplinks were lost when the badge was
in the zone): raised ``late`` (``AlertEngine._late_geofences``), never a crossing already
alerted. Per fence the badge is ``inside`` or not (``badge_geofence_state``,
unknown before its first evaluated point), and a transition is decided point by point with a
safety-biased hysteresis on the point's signed depth ``d`` (metres, > 0 inside) and margin
``h`` = its 95 % accuracy radius clipped to [``geofence_margin_min_m``, ``geofence_margin_max_m``]:

* restricted: enters as soon as ``d > 0`` (no missed entry), leaves only once ``d < -h`` (the
  whole accuracy circle is outside);
* permitted: leaves as soon as ``d < 0``, re-enters only once ``d > h``.

So the transition into the alarming state fires at the boundary, and the way back needs the
position to clear the boundary by its own uncertainty: a position jittering on a boundary raises
one alert, not one per uplink. Every transition raises an alert: ``geofence_enter`` or
``geofence_exit`` with ``details.alarm`` true for the alarming ones (entering a restricted zone,
leaving the permitted area; those also alert the wearer by downlink, codes 1 and 2) and false for
the all-clear ones. A badge's first evaluated point establishes its state; that raises an alert
only when the state is alarming (a badge switched on inside a restricted zone is reported).
``time`` is the badge time of the first point past the threshold.

**Panic.** The protocol's flag means "pressed since the last uplink", so every uplink that
carries it is one press: one ``panic`` alert (time = the uplink's t0), with the badge's newest
position in ``details``. Late uplinks too (a panic is never dropped); duplicates are not
uplinks. **Low battery**: the in-order uplink's status below ``low_battery_pct`` raises once,
re-armed at ``low_battery_pct + low_battery_hysteresis_pct``. **Offline**: each uplink sets
the badge's due time (newest reception + the facility's ``offline_timeout_s``) and re-arms it;
the checker raises; the first uplink after an ``offline`` alert raises
``back_online``, unless it was itself overdue on arrival (received longer than the timeout ago:
a network server's backlog), which leaves the badge reported offline. **No motion**
(``_no_motion``): a wearer still for the facility's ``no_motion_alert_s`` after walking, once
per stillness.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any, Protocol, cast

import numpy as np
from sqlalchemy import Connection, Table, bindparam, select
from sqlalchemy.dialects import postgresql, sqlite

from app.alerts.fences import RESTRICTED, Fence, FenceCache
from app.alerts.records import (
    BACK_ONLINE,
    GEOFENCE_ENTER,
    GEOFENCE_EXIT,
    LOW_BATTERY,
    NO_MOTION,
    PANIC,
    RaisedAlert,
    insert_alert,
    position_details,
)
from app.db.models import Alert, Badge, BadgeGeofenceState, Facility
from app.settings import Settings
from app.tracks.chunks import TrackArrays, to_datetime
from fusion.uplink import Uplink
from ingest.codec import AlertCode

log = logging.getLogger(__name__)

_STATE = cast(Table, BadgeGeofenceState.__table__)
_ALERTS = cast(Table, Alert.__table__)


def _upsert_state(module: Any) -> Any:
    statement = module.insert(_STATE)
    return statement.on_conflict_do_update(
        index_elements=["badge_id", "geofence_id"],
        set_={"inside": statement.excluded.inside, "since": statement.excluded.since},
    )


# Built once: the ingest's hot path executes them with parameters.
_STATES_OF_BADGE = select(_STATE.c.geofence_id, _STATE.c.inside, _STATE.c.since).where(
    _STATE.c.badge_id == bindparam("badge_id"))
# A late uplink's chain of geofence alerts from its t0 on (badge time order: late alerts are raised
# out of id order). Late uplinks are rare; the badge's alerts are few (retention).
_GEOFENCE_ALERTS_SINCE = select(_ALERTS.c.geofence_id, _ALERTS.c.type, _ALERTS.c.time).where(
    _ALERTS.c.badge_id == bindparam("badge_id"), _ALERTS.c.type.in_((GEOFENCE_ENTER, GEOFENCE_EXIT)),
    _ALERTS.c.geofence_id.is_not(None), _ALERTS.c.time >= bindparam("since"),
).order_by(_ALERTS.c.time, _ALERTS.c.id)
_UPSERT_STATE = {"postgresql": _upsert_state(postgresql), "sqlite": _upsert_state(sqlite)}


class BatteryBadge(Protocol):
    """What the low-battery rule reads of a badge (a locked row, or the ORM badge of an event)."""

    @property
    def id(self) -> int: ...
    @property
    def dev_eui(self) -> str: ...
    @property
    def facility_id(self) -> int: ...
    @property
    def low_battery_alerted(self) -> bool: ...


class AlertBadge(BatteryBadge, Protocol):
    """What the engine reads of the locked badge row."""

    @property
    def last_uplink_at(self) -> datetime | None: ...
    @property
    def position_time(self) -> datetime | None: ...
    @property
    def position_lat(self) -> float | None: ...
    @property
    def position_lon(self) -> float | None: ...
    @property
    def position_accuracy_m(self) -> float | None: ...
    @property
    def offline_alerted(self) -> bool: ...
    @property
    def offline_timeout_s(self) -> int | None: ...
    @property
    def geofence_version(self) -> int | None: ...
    @property
    def active(self) -> bool: ...
    @property
    def last_step_at(self) -> datetime | None: ...
    @property
    def no_motion_alerted(self) -> bool: ...
    @property
    def no_motion_alert_s(self) -> int: ...


# The columns of the locked badge row (and its facility) behind AlertBadge, read by the ingest's
# lock query: a rule that needs more badge state adds it here and to the protocol.
ALERT_BADGE_COLUMNS = (
    Badge.id, Badge.dev_eui, Badge.facility_id, Badge.low_battery_alerted, Badge.last_uplink_at,
    Badge.position_time, Badge.position_lat, Badge.position_lon, Badge.position_accuracy_m, Badge.offline_alerted,
    Facility.offline_timeout_s, Facility.geofence_version, Badge.active, Badge.last_step_at, Badge.no_motion_alerted,
    Facility.no_motion_alert_s,
)


@dataclass(frozen=True, slots=True)
class Transition:
    index: int  # of the point that crossed
    inside: bool  # the new state
    initial: bool  # the first state ever established for this badge and fence


def is_alarm(kind: str, inside: bool) -> bool:
    """Inside a restricted zone, or outside the permitted area."""
    return inside if kind == RESTRICTED else not inside


def transitions(kind: str, inside: bool | None, depth_m: np.ndarray, margin_m: np.ndarray) -> list[Transition]:
    """The state changes along the points (see the module docstring for the rule)."""
    n = len(depth_m)
    if n == 0:
        return []
    restricted = kind == RESTRICTED
    enter = depth_m > 0.0 if restricted else depth_m > margin_m
    leave = depth_m < -margin_m if restricted else depth_m < 0.0
    found: list[Transition] = []
    start = 0
    if inside is None:
        inside = bool(depth_m[0] > 0.0)
        found.append(Transition(0, inside, True))
        start = 1
    while start < n:
        hits = np.flatnonzero((leave if inside else enter)[start:])
        if hits.size == 0:
            break
        index = start + int(hits[0])
        inside = not inside
        found.append(Transition(index, inside, False))
        start = index + 1
    return found


def _point(points: TrackArrays, index: int) -> dict[str, Any]:
    accuracy = float(points.accuracy_m[index])
    return {"lat": float(points.lat_deg[index]), "lon": float(points.lon_deg[index]),
            "accuracy_m": round(accuracy, 2) if math.isfinite(accuracy) else None}


class AlertEngine:
    """One per pipeline (it holds the process's fence cache)."""

    def __init__(self, settings: Settings) -> None:
        self._settings = settings
        self.fences = FenceCache()

    def on_uplink(
        self,
        connection: Connection,
        badge: AlertBadge,
        *,
        received_at: datetime,
        changes: dict[str, Any],
        uplink: Uplink | None,
        points: TrackArrays,
        in_order: bool,
    ) -> list[RaisedAlert]:
        """Alerts of one stored (non-duplicate) uplink; badge columns go into ``changes``.

        ``points``: every track point this uplink's processing produced or recomputed (empty if
        none); ``in_order``: its status block is the badge's newest. Called before the badge
        row's single UPDATE (``changes`` already holds the uplink's position columns).
        """
        now = datetime.now(UTC)
        raised: list[RaisedAlert] = []

        def alert(type_: str, time: datetime, **kwargs: Any) -> None:
            raised.append(insert_alert(connection, facility_id=badge.facility_id, badge_id=badge.id,
                                       dev_eui=badge.dev_eui, type_=type_, time=time, created_at=now, **kwargs))

        # Liveness: every stored message, whatever its payload, shows the badge is alive.
        if "last_uplink_at" in changes:
            timeout_s = badge.offline_timeout_s or 900
            due = changes["last_uplink_at"] + timedelta(seconds=timeout_s)
            changes["offline_due_at"] = due
            # A message that was already overdue when it arrived (a network server flushing its
            # queue after an outage) does not end the silence: no back_online, no second offline.
            if badge.offline_alerted and due > now:
                changes["offline_alerted"] = False
                back = to_datetime(float(uplink.t0)) if uplink is not None else received_at
                alert(BACK_ONLINE, back, details={"last_uplink_at": received_at.isoformat()})
        if uplink is None:
            return raised

        cut_s = badge.position_time.timestamp() if badge.position_time is not None else -math.inf
        new = points if len(points) == 0 or points.time_s[0] > cut_s else points.take(points.time_s > cut_s)
        if len(new):
            self._geofences(connection, badge, new, alert)
        if not in_order and len(points) and points.time_s[0] <= cut_s:  # a replay into the past
            self._late_geofences(connection, badge, points.take(points.time_s >= float(uplink.t0)),
                                 float(uplink.t0), alert)

        if uplink.panic:
            alert(PANIC, to_datetime(float(uplink.t0)), details=_latest_position(badge, new, changes))

        status = uplink.status
        if in_order and status is not None and status.battery_pct is not None:
            raised.extend(self.on_battery(connection, badge, status.battery_pct, to_datetime(uplink.end_s),
                                          source="badge", changes=changes))
        if in_order:
            _no_motion(badge, uplink, new, changes, alert)
        return raised

    def on_battery(
        self, connection: Connection, badge: BatteryBadge, battery_pct: int, time: datetime, *, source: str,
        changes: dict[str, Any],
    ) -> list[RaisedAlert]:
        """The low-battery rule for one battery report, whichever its source: the badge's own
        status block (``"badge"``) or its network server's MAC-layer report (``"network"``,
        ChirpStack's status event). One alert per discharge: raised below the threshold, re-armed
        at threshold + hysteresis; the badge column goes into ``changes``."""
        threshold = self._settings.low_battery_pct
        if battery_pct < threshold and not badge.low_battery_alerted:
            changes["low_battery_alerted"] = True
            return [insert_alert(connection, facility_id=badge.facility_id, badge_id=badge.id, dev_eui=badge.dev_eui,
                                 type_=LOW_BATTERY, time=time, created_at=datetime.now(UTC),
                                 details={"battery_pct": battery_pct, "threshold_pct": threshold, "source": source})]
        if battery_pct >= threshold + self._settings.low_battery_hysteresis_pct and badge.low_battery_alerted:
            changes["low_battery_alerted"] = False
        return []


    def _geofences(self, connection: Connection, badge: AlertBadge, points: TrackArrays, alert: Any) -> None:
        fence_set = self.fences.fences(connection, badge.facility_id, badge.geofence_version or 0)
        if not fence_set.fences:
            return
        states = {row.geofence_id: row.inside for row in connection.execute(_STATES_OF_BADGE, {"badge_id": badge.id})}
        margin = self._margin_m(points)
        updates = []
        near = fence_set.any_in_bounds(points.lat_deg, points.lon_deg)
        for fence, is_near in zip(fence_set.fences, near.tolist()):
            inside = states.get(fence.id)
            # Outside a zone, the only transition is entering it, which needs a point inside it
            # (depth > 0 for restricted, > margin for permitted): none outside its bounds.
            if inside is False and not is_near:
                continue
            depth = fence.polygon.depth_m(points.lat_deg, points.lon_deg)
            found = transitions(fence.kind, inside, depth, margin)
            if not found:
                continue
            for change in found:
                if change.initial and not is_alarm(fence.kind, change.inside):
                    continue
                _raise(alert, fence, change, depth, points, late=False)
            last = found[-1]
            updates.append({"badge_id": badge.id, "geofence_id": fence.id, "inside": last.inside,
                            "since": to_datetime(float(points.time_s[last.index]))})
        if updates:
            connection.execute(_UPSERT_STATE[connection.dialect.name], updates)

    def _late_geofences(
        self, connection: Connection, badge: AlertBadge, replayed: TrackArrays, t0_s: float, alert: Any
    ) -> None:
        """Excursions that only a late uplink reveals (its uplinks were lost, then delivered).

        A replay recomputes the track from the late uplink's t0 (``replayed``: its points from
        there). Per fence, the badge's state at t0 follows from the chain of its geofence alerts
        (they alternate): the opposite of the first one after t0, else the stored state if it
        was established before t0 (else unknown: skipped). From a non-alarming state, the
        transitions along the recomputed points up to that next alert (or the newest point) are
        ones nobody was told of, but only a *complete* excursion, back to the state at t0, is
        new: an alarm still open there is that next alert's own crossing, re-timed by the replay,
        or (no next alert) the badge's current state, which its next in-order uplink evaluates
        from the stored state and raises in the usual way, telling the wearer. So a late
        excursion is raised entry and exit, ``details.late``, with no downlink (it is over) and
        the stored state unchanged.
        """
        fence_set = self.fences.fences(connection, badge.facility_id, badge.geofence_version or 0)
        if not fence_set.fences:
            return
        states = {row.geofence_id: row for row in connection.execute(_STATES_OF_BADGE, {"badge_id": badge.id})}
        next_alert: dict[int, tuple[bool, float]] = {}  # fence -> (it was an entry, its time)
        chain = connection.execute(_GEOFENCE_ALERTS_SINCE, {"badge_id": badge.id, "since": to_datetime(t0_s)})
        for fence_id, type_, time in chain:
            next_alert.setdefault(fence_id, (type_ == GEOFENCE_ENTER, time.timestamp()))
        near = fence_set.any_in_bounds(replayed.lat_deg, replayed.lon_deg)
        for fence, is_near in zip(fence_set.fences, near.tolist()):
            if fence.id in next_alert:
                entered, until_s = next_alert[fence.id]
                inside, points = not entered, replayed.take(replayed.time_s < until_s)
            elif (state := states.get(fence.id)) is not None and state.since.timestamp() <= t0_s:
                inside, points = state.inside, replayed
            else:
                continue
            if is_alarm(fence.kind, inside) or len(points) == 0:
                continue
            if not is_near and fence.kind == RESTRICTED:  # no point of ``replayed`` can enter it
                continue
            depth = fence.polygon.depth_m(points.lat_deg, points.lon_deg)
            found = transitions(fence.kind, inside, depth, self._margin_m(points))
            if found and found[-1].inside == inside:
                for change in found:
                    _raise(alert, fence, change, depth, points, late=True)

    def _margin_m(self, points: TrackArrays) -> np.ndarray:
        """Each point's hysteresis margin: its 95 % radius clipped to the configured range."""
        accuracy = np.asarray(points.accuracy_m, dtype=np.float64)
        low, high = self._settings.geofence_margin_min_m, self._settings.geofence_margin_max_m
        return np.clip(np.where(np.isfinite(accuracy), accuracy, high), low, max(low, high))


def _raise(alert: Any, fence: Fence, change: Transition, depth: np.ndarray, points: TrackArrays, *,
           late: bool) -> None:
    """One transition's alert; an alarming one, unless late, also alerts the wearer (command 0x04)."""
    alarm = is_alarm(fence.kind, change.inside)
    code = None
    if alarm and not late:
        code = AlertCode.RESTRICTED_ZONE if fence.kind == RESTRICTED else AlertCode.LEFT_PERMITTED_AREA
    details = {"geofence_name": fence.name, "kind": fence.kind, "alarm": alarm, "initial": change.initial,
               "late": late, "depth_m": round(float(depth[change.index]), 2), **_point(points, change.index)}
    alert(GEOFENCE_ENTER if change.inside else GEOFENCE_EXIT, to_datetime(float(points.time_s[change.index])),
          geofence_id=fence.id, details=details, downlink_code=code)


def _last_step_s(uplink: Uplink) -> float | None:
    """Badge time of the uplink's newest step (the end of its last segment with steps)."""
    end_s, last_s = float(uplink.t0), None
    for segment in uplink.segments:
        end_s += segment.duration_s
        if segment.steps:
            last_s = end_s
    return last_s


def _no_motion(badge: AlertBadge, uplink: Uplink, new: TrackArrays, changes: dict[str, Any], alert: Any) -> None:
    """``no_motion`` ("man down"): a wearer who has walked and then takes no step for the
    facility's ``no_motion_alert_s`` (0 = off) is reported once, with the newest position, at
    the badge time the limit was reached; the next step re-arms it. Only the newest (in-order)
    uplink says whether the wearer moves now; an inactive badge (not worn) is never reported."""
    last_step_s = _last_step_s(uplink)
    if last_step_s is not None:
        changes["last_step_at"] = to_datetime(last_step_s)
        if badge.no_motion_alerted:
            changes["no_motion_alerted"] = False
        return
    limit_s = badge.no_motion_alert_s
    if not limit_s or not badge.active or badge.no_motion_alerted or badge.last_step_at is None:
        return
    since_s = badge.last_step_at.timestamp()
    still_s = uplink.end_s - since_s
    if still_s >= limit_s:
        changes["no_motion_alerted"] = True
        alert(NO_MOTION, to_datetime(since_s + limit_s),
              details={"still_s": round(still_s), "limit_s": limit_s,
                       "last_step_at": to_datetime(since_s).isoformat(), **_latest_position(badge, new, changes)})


def _latest_position(badge: AlertBadge, new: TrackArrays, changes: dict[str, Any]) -> dict[str, Any]:
    """The badge's newest position after this uplink: its newest new point, else the row's."""
    if len(new):
        index = int(np.argmax(new.time_s))
        return {"time": to_datetime(float(new.time_s[index])).isoformat(), **_point(new, index)}
    if "position_time" in changes:
        return position_details(*(changes[name] for name in (
            "position_time", "position_lat", "position_lon", "position_accuracy_m")))
    # read with the badge lock
    return position_details(badge.position_time, badge.position_lat, badge.position_lon, badge.position_accuracy_m)
