"""How the demo's simulated wearers answer an evacuation: a badge that receives the evacuate
alert (command 0x04 code 3) stops its round and walks to the muster point along the aisles, then
waits there, with a GNSS fix in every uplink (as a badge in alarm mode would), so the control
room's muster board can be followed from the Evacuate button to the last wearer in.

``SendingSchedule`` is the demo's uplink queue in badge-time order; replacing a badge's walk
drops its remaining uplinks and queues the new walk's, numbered on from the last frame counter.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

from app.cli.site_plan import MUSTER_M
from fusion.geodesy import LocalFrame
from fusion.simulator import GnssAttempts, Phase, Scenario, Stand, Walk, simulate

MUSTER_POINT_M = ((MUSTER_M[0][0] + MUSTER_M[0][1]) / 2, (MUSTER_M[1][0] + MUSTER_M[1][1]) / 2)
WAIT_AT_MUSTER_S = 600.0
UPLINK_INTERVAL_S = 30.0


@dataclass(order=True)
class Pending:
    due_s: float  # badge time at which the uplink is sent (end of its last segment)
    badge: int
    f_cnt: int
    index: int = field(compare=False)  # the uplink's index in the badge's current walk
    generation: int = field(compare=False)  # which walk of the badge it belongs to


class SendingSchedule:
    """Every badge's uplinks merged by badge time; a badge's walk can be replaced mid-run."""

    def __init__(self, fleet: list[GnssAttempts]) -> None:
        self.fleet = list(fleet)
        self._generation = [0] * len(fleet)
        self._heap: list[Pending] = []
        for badge, attempts in enumerate(self.fleet):
            self._queue(badge, attempts, first_f_cnt=0)

    def _queue(self, badge: int, attempts: GnssAttempts, first_f_cnt: int) -> None:
        for index, uplink in enumerate(attempts.walk.uplinks):
            pending = Pending(uplink.end_s, badge, first_f_cnt + index, index, self._generation[badge])
            heapq.heappush(self._heap, pending)

    def next(self) -> Pending | None:
        while self._heap:
            item = heapq.heappop(self._heap)
            if item.generation == self._generation[item.badge]:
                return item
        return None

    def replace(self, badge: int, attempts: GnssAttempts, first_f_cnt: int) -> None:
        self._generation[badge] += 1
        self.fleet[badge] = attempts
        self._queue(badge, attempts, first_f_cnt)


def evacuation_walk(current: GnssAttempts, from_s: int, seed: int) -> GnssAttempts:
    """The wearer of ``current``, from where it truly is at badge time ``from_s``, to the muster
    point: north-south first, then east-west (the aisles), then standing there."""
    frame: LocalFrame = current.walk.frame
    north, east = current.walk.truth.position_at(float(from_s))
    target_n, target_e = MUSTER_POINT_M
    walk_m = abs(target_n - float(north)) + abs(target_e - float(east))
    scenario = Scenario(
        name="evacuation", duration_s=walk_m / 1.0 + WAIT_AT_MUSTER_S, start_north_m=float(north),
        start_east_m=float(east), legs=(Walk(target_n, float(east)), Walk(target_n, target_e), Stand(WAIT_AT_MUSTER_S)),
        fix_schedule=(Phase(math.inf, UPLINK_INTERVAL_S),), uplink_schedule=(Phase(math.inf, UPLINK_INTERVAL_S),),
        style="long",  # hurrying
    )
    walk = simulate(scenario, seed, start_time_s=from_s, frame=frame)
    return GnssAttempts(walk, dense_until_s=math.inf, scheduled=frozenset())
