"""A badge's GNSS and radio activity from its raw archive, and what it costs in battery days.

Every uplink the network received was transmitted, so the archive (``uplinks``) is the badge's
radio log: its payload length, and its spreading factor and bandwidth as the network server
reported them (``radio``; SF7 at 125 kHz where the server said nothing), give its airtime and
charge; a payload whose header carries the G flag held a GNSS fix, and the time between those
uplinks says whether each fix was a hot, warm or cold start. ``fusion.energy`` integrates that
activity event by event over the span it covers, with the facility's battery capacity: the
battery days the badge would last if it kept doing what it did (docs/energy.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.common.time import as_utc
from app.db.models import Uplink
from fusion.energy import BadgeEnergyModel, UplinkEvent, integrated_days, usage_of

DEFAULT_SPREADING_FACTOR = 7
DEFAULT_BANDWIDTH_HZ = 125e3
PROTOCOL_VERSION = 1
FIX_FLAG = 0x01  # header bit0 G (protocol v1)


@dataclass(frozen=True, slots=True)
class BadgeEnergy:
    """Counts over the window; rates and days over the span from its first to its last uplink
    (None without a span: fewer than two uplinks)."""

    uplinks: int
    fixes: int
    first_uplink_at: datetime | None = None
    last_uplink_at: datetime | None = None
    fixes_per_h: float | None = None
    uplinks_per_h: float | None = None
    airtime_s_per_h: float | None = None
    battery_days: float | None = None


def _carries_fix(payload: bytes, f_port: int | None) -> bool:
    return f_port == 1 and len(payload) > 0 and payload[0] >> 4 == PROTOCOL_VERSION and bool(payload[0] & FIX_FLAG)


def _uplink_event(payload: bytes, radio: dict[str, object] | None) -> UplinkEvent:
    radio = radio or {}
    spreading_factor = radio.get("spreading_factor")
    bandwidth_hz = radio.get("bandwidth_hz")
    return UplinkEvent(
        len(payload),
        spreading_factor if isinstance(spreading_factor, int) and 6 <= spreading_factor <= 12
        else DEFAULT_SPREADING_FACTOR,
        float(bandwidth_hz) if isinstance(bandwidth_hz, int | float) and bandwidth_hz > 0 else DEFAULT_BANDWIDTH_HZ,
    )


def badge_energy(session: Session, badge_id: int, battery_mah: float, since: datetime) -> BadgeEnergy:
    """The badge's activity received since ``since``."""
    rows = session.execute(
        select(Uplink.received_at, Uplink.payload, Uplink.f_port, Uplink.radio)
        .where(Uplink.badge_id == badge_id, Uplink.received_at >= since)
        .order_by(Uplink.received_at)
    ).all()
    fix_times_s = [as_utc(row.received_at).timestamp() for row in rows if _carries_fix(row.payload, row.f_port)]
    if not rows:
        return BadgeEnergy(uplinks=0, fixes=0)
    first, last = as_utc(rows[0].received_at), as_utc(rows[-1].received_at)
    span_s = (last - first).total_seconds()
    if span_s <= 0.0:
        return BadgeEnergy(uplinks=len(rows), fixes=len(fix_times_s), first_uplink_at=first, last_uplink_at=last)
    uplinks = [_uplink_event(row.payload, row.radio) for row in rows]
    usage = usage_of(span_s, fix_times_s, uplinks)
    model = BadgeEnergyModel(battery_mah=battery_mah)
    return BadgeEnergy(
        uplinks=len(uplinks),
        fixes=len(fix_times_s),
        first_uplink_at=first,
        last_uplink_at=last,
        fixes_per_h=usage.fixes_per_h(),
        uplinks_per_h=usage.uplinks_per_h(),
        airtime_s_per_h=usage.airtime_s_per_h(model.radio),
        battery_days=integrated_days(model, usage),
    )
