"""``/badges``: the fleet of a facility with latest fused position, battery and filter health; an
operator deletes a badge to resolve a device conflict (docs/operations.md "Facilities and devices")."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, status
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from app.access.audit import record_access, record_access_per_facility
from app.access.auth import Principal, facility_scope, require_role
from app.api.deps import (
    AUTH_ERRORS,
    FacilityFilter,
    Text,
    error_responses,
    get_session,
)
from app.api.paging import ListLimit, ListOffset
from app.db.models import Badge, Facility
from app.tracks.energy import badge_energy
from ingest.messages import DEV_EUI_PATTERN

router = APIRouter(tags=["badges"], responses=AUTH_ERRORS)

DevEuiPath = Annotated[
    str, Path(pattern=DEV_EUI_PATTERN, description="16 hex digits, case-insensitive", examples=["70b3d57ed0001a2b"])
]

READERS = ("manager", "admin")
WRITERS = ("admin",)


class Position(BaseModel):
    """A fused position: the filter's estimate at ``time`` (badge time)."""

    time: datetime = Field(examples=["2026-12-12T05:06:24.500Z"])
    lat: float = Field(examples=[-23.5614])
    lon: float = Field(examples=[-46.6559])
    accuracy_m: float | None = Field(
        default=None, description="radius of the 95 % circle under the filter covariance", examples=[4.2]
    )
    heading_deg: float | None = Field(default=None, description="clockwise from north", examples=[87.5])


class FilterHealth(BaseModel):
    """The badge filter's self-assessment (``BadgeFilter.summary()`` after the newest uplink)."""

    model_config = ConfigDict(extra="allow")

    gyro_bias_deg_s: float | None = Field(default=None, examples=[0.42])
    step_constant_k: float | None = Field(default=None, description="Weinberg step constant", examples=[0.51])
    sigma_position_m: float | None = Field(default=None, examples=[2.1])
    outliers_rejected: int | None = Field(
        default=None, description="GNSS fixes the filter's gate rejected (withdrawn ones are in fixes_withdrawn)",
        examples=[1])
    fixes_withdrawn: int | None = Field(
        default=None, description="GNSS fixes the filter accepted and withdrew later as outliers, when the fixes "
                                  "after them contradicted them (not counted in outliers_rejected)", examples=[0])
    reinitialisations: int | None = Field(default=None, examples=[0])
    gaps: int | None = Field(default=None, description="lost-uplink gaps detected", examples=[2])
    gap_seconds: float | None = Field(default=None, examples=[60.0])
    steps: int | None = Field(default=None, examples=[5321])
    fixes_used: int | None = Field(default=None, examples=[37])
    hacc_scale: float | None = Field(
        default=None, description="ratio of a fix's true error to the hAcc it reports, in use: the prior (1) and "
                                  "the learnt ratio averaged by their posterior probabilities", examples=[1.2]
    )
    hacc_scale_learnt: float | None = Field(
        default=None, description="the ratio learnt from this badge's fixes alone", examples=[1.21]
    )
    hacc_scale_evidence: float | None = Field(
        default=None, description="posterior probability that this badge's ratio differs from the prior (0.5: "
                                  "nothing seen yet)", examples=[0.97]
    )


class BadgeOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "dev_eui": "70b3d57ed0001a2b", "facility_id": 1, "display_name": "Badge 12", "wearer": "night shift, dock 3",
        "active": True, "network": "ttn", "application_id": "warehouse-badges",
        "first_seen_at": "2026-12-01T08:00:00Z", "last_uplink_at": "2026-12-12T05:06:30.120Z",
        "last_fix_at": "2026-12-12T05:02:10Z", "battery_pct": 81, "firmware": 3, "temperature_c": 24,
        "position": {"time": "2026-12-12T05:06:24.500Z", "lat": -23.5614, "lon": -46.6559, "accuracy_m": 4.2,
                     "heading_deg": 87.5},
        "filter": {"gyro_bias_deg_s": 0.42, "step_constant_k": 0.51, "sigma_position_m": 2.1,
                   "outliers_rejected": 1, "fixes_withdrawn": 0, "reinitialisations": 0, "gaps": 2, "gap_seconds": 60.0,
                   "steps": 5321, "fixes_used": 37, "hacc_scale": 1.2,
                   "hacc_scale_learnt": 1.21, "hacc_scale_evidence": 0.97},
    }]})

    dev_eui: str = Field(examples=["70b3d57ed0001a2b"])
    facility_id: int = Field(examples=[1])
    display_name: str | None = Field(default=None, examples=["Badge 12"])
    wearer: str | None = Field(default=None, examples=["night shift, dock 3"])
    active: bool = True
    network: str | None = Field(default=None, examples=["ttn"])
    application_id: str | None = Field(default=None, examples=["warehouse-badges"])
    first_seen_at: datetime
    last_uplink_at: datetime | None = Field(default=None, description="network-server reception time")
    last_fix_at: datetime | None = Field(default=None, description="badge time of the newest GNSS fix")
    fix_requested_at: datetime | None = Field(
        default=None, description="when the backend last asked the badge for a GNSS fix (reception time of the "
                                  "uplink whose accuracy exceeded the facility's accuracy_target_m)")
    battery_pct: int | None = Field(default=None, examples=[81])
    firmware: int | None = Field(default=None, examples=[3])
    temperature_c: int | None = Field(default=None, examples=[24])
    position: Position | None = None
    filter: FilterHealth | None = None


class BadgeUpdate(BaseModel):
    """Metadata an admin sets; fields left out stay as they are."""

    model_config = ConfigDict(extra="forbid")

    display_name: Text | None = Field(default=None, max_length=200, examples=["Badge 12"])
    wearer: Text | None = Field(default=None, max_length=200, examples=["night shift, dock 3"])
    active: bool | None = Field(default=None, examples=[True])


def _summary_number(summary: dict[str, Any], name: str) -> Any:
    value = summary.get(name)
    return value if isinstance(value, int | float) and not isinstance(value, bool) else None


def badge_out(badge: Badge) -> BadgeOut:
    position = None
    if badge.position_time is not None and badge.position_lat is not None and badge.position_lon is not None:
        position = Position(
            time=badge.position_time,
            lat=badge.position_lat,
            lon=badge.position_lon,
            accuracy_m=badge.position_accuracy_m,
            heading_deg=badge.position_heading_deg,
        )
    health = None
    if isinstance(badge.filter_summary, dict):
        summary = badge.filter_summary
        health = FilterHealth(**{name: _summary_number(summary, name) for name in FilterHealth.model_fields})
    return BadgeOut(
        dev_eui=badge.dev_eui,
        facility_id=badge.facility_id,
        display_name=badge.display_name,
        wearer=badge.wearer,
        active=bool(badge.active),
        network=badge.network,
        application_id=badge.application_id,
        first_seen_at=badge.first_seen_at,
        last_uplink_at=badge.last_uplink_at,
        last_fix_at=badge.last_fix_at,
        fix_requested_at=badge.fix_requested_at,
        battery_pct=badge.battery_pct,
        firmware=badge.firmware,
        temperature_c=badge.temperature_c,
        position=position,
        filter=health,
    )


def find_badge(session: Session, principal: Principal, dev_eui: str) -> Badge:
    """The badge ``dev_eui`` visible to ``principal``, else 404 (also for another facility's)."""
    query = select(Badge).where(Badge.dev_eui == dev_eui.lower())
    scope = facility_scope(principal)
    if scope is not None:
        query = query.where(Badge.facility_id == scope)
    badge = session.scalars(query).first()
    if badge is None:
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="badge not found")
    return badge


@router.get(
    "/badges",
    response_model=list[BadgeOut],
    responses=error_responses(404, 422),
    summary="List badges with their latest position",
)
def list_badges(
    request: Request,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    facility: FacilityFilter = None,
    active: Annotated[bool | None, Query(description="only active (true) or inactive (false) badges")] = None,
    limit: ListLimit = 1000,
    offset: ListOffset = 0,
) -> list[BadgeOut]:
    query = select(Badge).order_by(Badge.dev_eui).limit(limit).offset(offset)
    scope = facility_scope(principal, facility)
    if scope is not None:
        query = query.where(Badge.facility_id == scope)
    if active is not None:
        query = query.where(Badge.active.is_(active))
    badges = list(session.scalars(query))
    # Each badge carries its wearer's latest position: a location read.
    record_access_per_facility(request.app.state.session_factory, principal, action="badges",
                               facility_ids=(badge.facility_id for badge in badges), scope=scope)
    return [badge_out(badge) for badge in badges]


@router.get(
    "/badges/{dev_eui}",
    response_model=BadgeOut,
    responses=error_responses(404, 422),
    summary="One badge: latest position, battery, last uplink, filter health",
)
def get_badge(
    request: Request,
    dev_eui: DevEuiPath,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
) -> BadgeOut:
    badge = find_badge(session, principal, dev_eui)
    record_access(request.app.state.session_factory, principal, action="badges", facility_id=badge.facility_id,
                  badge=badge.dev_eui)
    return badge_out(badge)


@router.put(
    "/badges/{dev_eui}",
    response_model=BadgeOut,
    responses=error_responses(404, 422),
    summary="Set a badge's display name, wearer label, active flag",
)
def update_badge(
    request: Request,
    dev_eui: DevEuiPath,
    body: BadgeUpdate,
    principal: Annotated[Principal, Depends(require_role(*WRITERS))],
    session: Annotated[Session, Depends(get_session)],
) -> BadgeOut:
    badge = find_badge(session, principal, dev_eui)
    changes = body.model_dump(include=body.model_fields_set)
    if changes.get("active", True) is None:
        raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail="active must be true or false")
    for name, value in changes.items():
        setattr(badge, name, value)
    session.commit()
    # The answer carries the badge's latest position, like a read.
    record_access(request.app.state.session_factory, principal, action="badges", facility_id=badge.facility_id,
                  badge=badge.dev_eui)
    return badge_out(badge)


class BadgeEnergyOut(BaseModel):
    """What the badge did over the span of its uplinks in the window, and the battery days it would
    last doing so (fusion.energy with the facility's battery_capacity_mah; docs/energy.md)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "window_hours": 24, "first_uplink_at": "2026-12-12T05:00:00Z", "last_uplink_at": "2026-12-12T13:00:00Z",
        "uplinks": 1080, "fixes": 120, "fixes_per_h": 15.0, "uplinks_per_h": 135.0, "airtime_s_per_h": 9.8,
        "battery_capacity_mah": 1000.0, "battery_days": 39.1,
    }]})

    window_hours: int
    first_uplink_at: datetime | None = None
    last_uplink_at: datetime | None = None
    uplinks: int = Field(description="uplinks received from the badge in the window")
    fixes: int = Field(description="of them, uplinks carrying a GNSS fix")
    fixes_per_h: float | None = None
    uplinks_per_h: float | None = None
    airtime_s_per_h: float | None = Field(
        default=None, description="LoRa time on air per hour (SX127x formula; the network's SF/BW, else SF7/125 kHz)")
    battery_capacity_mah: float
    battery_days: float | None = Field(
        default=None, description="rates and days cover the span from the first to the last uplink of the window; "
                                  "null with fewer than two uplinks")


@router.get(
    "/badges/{dev_eui}/energy",
    response_model=BadgeEnergyOut,
    responses=error_responses(404, 422),
    summary="A badge's GNSS fixes, uplinks, airtime per hour and estimated battery days",
)
def get_badge_energy(
    dev_eui: DevEuiPath,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    hours: Annotated[int, Query(ge=1, le=24 * 30, description="window: uplinks received in the last hours")] = 24,
) -> BadgeEnergyOut:
    badge = find_badge(session, principal, dev_eui)
    facility = session.get(Facility, badge.facility_id)
    battery_mah = facility.battery_capacity_mah if facility is not None else 1000.0
    energy = badge_energy(session, badge.id, battery_mah, datetime.now(UTC) - timedelta(hours=hours))
    return BadgeEnergyOut(
        window_hours=hours, first_uplink_at=energy.first_uplink_at, last_uplink_at=energy.last_uplink_at,
        uplinks=energy.uplinks, fixes=energy.fixes, fixes_per_h=energy.fixes_per_h,
        uplinks_per_h=energy.uplinks_per_h, airtime_s_per_h=energy.airtime_s_per_h,
        battery_capacity_mah=battery_mah, battery_days=energy.battery_days,
    )


@router.delete(
    "/badges/{dev_eui}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=error_responses(404, 422),
    summary="Delete a badge with its track, raw uplinks and alerts (operators: resolves a device conflict)",
)
def delete_badge(
    dev_eui: DevEuiPath,
    principal: Annotated[Principal, Depends(require_role())],
    session: Annotated[Session, Depends(get_session)],
) -> None:
    """The badge held under a DevEUI by the wrong facility (a squatter's, or one left behind when a
    device moved to another application) goes, with everything stored of it (database cascade);
    the owner's next uplink creates the badge in the facility of its application. Operators only:
    it reaches across facilities by nature."""
    badge = find_badge(session, principal, dev_eui)
    session.execute(delete(Badge).where(Badge.id == badge.id))
    session.commit()
