"""``/facilities``: the tenants of the deployment. Operators create, change and delete them;
a facility's own admins and managers may read their facility (origin, time zone, settings)."""

from __future__ import annotations

from datetime import UTC, datetime
from functools import lru_cache
from typing import Annotated
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError, available_timezones

from fastapi import (
    APIRouter,
    Depends,
    HTTPException,
    Path,
    Query,
    Request,
    Response,
    status,
)
from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from app.access.auth import Principal, facility_scope, require_role
from app.api.deps import AUTH_ERRORS, MAX_ID, Text, error_responses, get_session
from app.api.paging import ListLimit, ListOffset
from app.db.models import Badge, Facility, FacilityApplication
from app.pipeline.facilities import OriginLocked, move_origin
from fusion.energy import BadgeEnergyModel
from fusion.gnss_cost import FRONT_PROFILE, FRONT_SEEDS, target_costs

router = APIRouter(tags=["facilities"], responses=AUTH_ERRORS)

FacilityId = Annotated[int, Path(ge=1, le=MAX_ID, description="facility id")]


class Origin(BaseModel):
    """Origin of the facility's local north-east-down frame."""

    model_config = ConfigDict(extra="forbid")

    lat: float = Field(ge=-90.0, le=90.0, examples=[-23.5614])
    lon: float = Field(ge=-180.0, le=180.0, examples=[-46.6559])


@lru_cache(maxsize=1)
def _known_timezones() -> frozenset[str]:
    return frozenset(available_timezones()) | {"UTC"}


def _check_timezone(value: str | None) -> str | None:
    if value is None:
        return None
    try:
        if value not in _known_timezones():
            raise ZoneInfoNotFoundError(value)
        ZoneInfo(value)
    except (ZoneInfoNotFoundError, ValueError):
        raise ValueError(f"unknown time zone {value!r} (an IANA name such as 'America/Sao_Paulo')") from None
    return value


def _check_applications(value: list[str] | None) -> list[str] | None:
    if value is None:
        return None
    cleaned = [item.strip() for item in value]
    if any(not item for item in cleaned):
        raise ValueError("application ids must not be empty")
    if len(set(cleaned)) != len(cleaned):
        raise ValueError("application ids must be unique")
    return cleaned


# Bounds shared by the create/read and the update models.
Timezone = Annotated[str, Field(max_length=64)]
AccuracyTargetM = Annotated[float, Field(gt=0.0, le=10_000.0)]
OfflineTimeoutS = Annotated[int, Field(ge=1, le=30 * 86400)]
NoMotionAlertS = Annotated[int, Field(ge=0, le=86400, description=(
    "seconds a wearer who has walked may take no step before a no_motion alert is raised; 0 = off"))]
RetentionDays = Annotated[int, Field(ge=1, le=36500)]
DailyDownlinkBudget = Annotated[int, Field(ge=0, le=1000, description=(
    "downlinks the GNSS interval policy may send a badge in any 24 h (BADGETRACK_GNSS_POLICY=interval)"))]
BatteryCapacityMah = Annotated[float, Field(gt=0.0, le=100_000.0, description=(
    "capacity of the badges' cell, for their battery-days estimate (GET /badges/{dev_eui}/energy)"))]
ApplicationIds = Annotated[list[Annotated[Text, Field(min_length=1, max_length=200)]], Field(max_length=1000)]


class _FacilityFields(BaseModel):
    """The checks pydantic's bounds cannot express, for the full and the partial (update) models."""

    model_config = ConfigDict(extra="forbid")

    @field_validator("timezone", check_fields=False)
    @classmethod
    def _valid_timezone(cls, value: str | None) -> str | None:
        return _check_timezone(value)

    @field_validator("applications", check_fields=False)
    @classmethod
    def _valid_applications(cls, value: list[str] | None) -> list[str] | None:
        return _check_applications(value)


class FacilityBase(_FacilityFields):
    origin: Origin | None = Field(default=None, description="null = set from the first GNSS fix")
    timezone: Timezone = Field(default="UTC", examples=["America/Sao_Paulo"])
    accuracy_target_m: AccuracyTargetM = Field(default=10.0, examples=[10.0])
    offline_timeout_s: OfflineTimeoutS = Field(default=900, examples=[900])
    no_motion_alert_s: NoMotionAlertS = Field(default=0, examples=[600])
    process_simulated_uplinks: StrictBool = Field(
        default=False, description="process uplinks the network server marks as simulated (The Things Stack's "
        "'Simulate uplink') into the live state; false: archive them apart (status 'simulated')",
    )
    retention_days: RetentionDays = Field(default=90, description="raw uplinks and tracks kept this long")
    battery_capacity_mah: BatteryCapacityMah = Field(default=1000.0, examples=[1000.0])
    daily_downlink_budget: DailyDownlinkBudget = Field(default=10, examples=[10])
    applications: ApplicationIds = Field(
        default_factory=list, description="network-server application ids mapped to this facility",
        examples=[["warehouse-badges"]],
    )


class FacilityCreate(FacilityBase):
    name: Text = Field(min_length=1, max_length=200, pattern=r"\S", examples=["sao-paulo-dc"])
    retention_days: RetentionDays | None = Field(  # type: ignore[assignment]
        default=None, description="null = the deployment default (BADGETRACK_RETENTION_DAYS)"
    )


class FacilityUpdate(_FacilityFields):
    """Fields left out stay as they are."""

    name: Text | None = Field(default=None, min_length=1, max_length=200, pattern=r"\S")
    origin: Origin | None = None
    timezone: Timezone | None = None
    accuracy_target_m: AccuracyTargetM | None = None
    offline_timeout_s: OfflineTimeoutS | None = None
    no_motion_alert_s: NoMotionAlertS | None = None
    process_simulated_uplinks: StrictBool | None = None
    retention_days: RetentionDays | None = None
    battery_capacity_mah: BatteryCapacityMah | None = None
    daily_downlink_budget: DailyDownlinkBudget | None = None
    applications: ApplicationIds | None = None


class FacilityOut(FacilityBase):
    model_config = ConfigDict(extra="ignore", json_schema_extra={"examples": [{
        "id": 1, "name": "sao-paulo-dc", "origin": {"lat": -23.5614, "lon": -46.6559}, "timezone": "America/Sao_Paulo",
        "accuracy_target_m": 10.0, "offline_timeout_s": 900, "no_motion_alert_s": 600,
        "process_simulated_uplinks": False, "retention_days": 90, "battery_capacity_mah": 1000.0,
        "daily_downlink_budget": 10, "applications": ["warehouse-badges"],
        "created_at": "2026-12-01T08:00:00Z", "badges": 120,
    }]})

    id: int = Field(examples=[1])
    name: str = Field(examples=["sao-paulo-dc"])
    created_at: datetime
    badges: int = Field(description="badges in this facility", examples=[120])


# Columns copied as they are from an update; none of them may be set to null.
_PLAIN_FIELDS = ("timezone", "accuracy_target_m", "offline_timeout_s", "no_motion_alert_s",
                 "process_simulated_uplinks", "retention_days", "battery_capacity_mah", "daily_downlink_budget")


def _conflict(detail: str) -> HTTPException:
    return HTTPException(status_code=status.HTTP_409_CONFLICT, detail=detail)


def facility_out(session: Session, facility: Facility) -> FacilityOut:
    applications = list(
        session.scalars(
            select(FacilityApplication.application_id)
            .where(FacilityApplication.facility_id == facility.id)
            .order_by(FacilityApplication.application_id)
        )
    )
    badge_count = session.scalar(select(func.count()).select_from(Badge).where(Badge.facility_id == facility.id)) or 0
    origin = None
    if facility.origin_lat is not None and facility.origin_lon is not None:
        origin = Origin(lat=facility.origin_lat, lon=facility.origin_lon)
    return FacilityOut(
        id=facility.id,
        name=facility.name,
        origin=origin,
        timezone=facility.timezone,
        accuracy_target_m=facility.accuracy_target_m,
        offline_timeout_s=facility.offline_timeout_s,
        no_motion_alert_s=facility.no_motion_alert_s,
        process_simulated_uplinks=facility.process_simulated_uplinks,
        retention_days=facility.retention_days,
        battery_capacity_mah=facility.battery_capacity_mah,
        daily_downlink_budget=facility.daily_downlink_budget,
        applications=applications,
        created_at=facility.created_at,
        badges=badge_count,
    )


def visible_facility(session: Session, principal: Principal, facility_id: int) -> Facility:
    facility_scope(principal, facility_id)  # 404 for another facility's key
    facility = session.get(Facility, facility_id)
    if facility is None:
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="facility not found")
    return facility


def _name_taken(session: Session, name: str, except_id: int | None = None) -> bool:
    query = select(Facility.id).where(Facility.name == name)
    if except_id is not None:
        query = query.where(Facility.id != except_id)
    return session.scalars(query).first() is not None


def _set_applications(session: Session, facility_id: int, applications: list[str]) -> None:
    taken = session.scalars(
        select(FacilityApplication).where(
            FacilityApplication.application_id.in_(applications), FacilityApplication.facility_id != facility_id
        )
    ).first()
    if taken is not None:
        raise _conflict(f"application {taken.application_id!r} already belongs to facility {taken.facility_id}")
    session.execute(delete(FacilityApplication).where(FacilityApplication.facility_id == facility_id))
    session.add_all(FacilityApplication(application_id=item, facility_id=facility_id) for item in applications)


@router.get("/facilities", response_model=list[FacilityOut], responses=error_responses(422), summary="List facilities")
def list_facilities(
    principal: Annotated[Principal, Depends(require_role("admin", "manager"))],
    session: Annotated[Session, Depends(get_session)],
    limit: ListLimit = 1000,
    offset: ListOffset = 0,
) -> list[FacilityOut]:
    query = select(Facility).order_by(Facility.id).limit(limit).offset(offset)
    scope = facility_scope(principal)
    if scope is not None:
        query = query.where(Facility.id == scope)
    return [facility_out(session, facility) for facility in session.scalars(query)]


@router.post(
    "/facilities",
    response_model=FacilityOut,
    status_code=status.HTTP_201_CREATED,
    responses=error_responses(409, 422),
    summary="Create a facility (operator)",
)
def create_facility(
    request: Request,
    body: FacilityCreate,
    principal: Annotated[Principal, Depends(require_role(operator=True))],
    session: Annotated[Session, Depends(get_session)],
) -> FacilityOut:
    name = body.name.strip()
    if _name_taken(session, name):
        raise _conflict(f"a facility named {name!r} exists")
    facility = Facility(
        name=name,
        origin_lat=body.origin.lat if body.origin else None,
        origin_lon=body.origin.lon if body.origin else None,
        timezone=body.timezone,
        accuracy_target_m=body.accuracy_target_m,
        offline_timeout_s=body.offline_timeout_s,
        no_motion_alert_s=body.no_motion_alert_s,
        process_simulated_uplinks=body.process_simulated_uplinks,
        retention_days=body.retention_days or request.app.state.settings.retention_days,
        battery_capacity_mah=body.battery_capacity_mah,
        daily_downlink_budget=body.daily_downlink_budget,
        created_at=datetime.now(UTC),
    )
    session.add(facility)
    session.flush()
    _set_applications(session, facility.id, body.applications)
    session.commit()
    return facility_out(session, facility)


@router.get(
    "/facilities/{facility_id}", response_model=FacilityOut, responses=error_responses(404, 422), summary="One facility"
)
def get_facility(
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role("admin", "manager"))],
    session: Annotated[Session, Depends(get_session)],
) -> FacilityOut:
    return facility_out(session, visible_facility(session, principal, facility_id))


@router.put(
    "/facilities/{facility_id}",
    response_model=FacilityOut,
    responses=error_responses(404, 409, 422),
    summary="Change a facility (operator)",
)
def update_facility(
    facility_id: FacilityId,
    body: FacilityUpdate,
    principal: Annotated[Principal, Depends(require_role(operator=True))],
    session: Annotated[Session, Depends(get_session)],
) -> FacilityOut:
    facility = visible_facility(session, principal, facility_id)
    changes = body.model_fields_set
    for field in _PLAIN_FIELDS:
        if field in changes and getattr(body, field) is None:
            raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail=f"{field} must not be null")
    if "name" in changes and body.name is not None:
        name = body.name.strip()
        if _name_taken(session, name, except_id=facility.id):
            raise _conflict(f"a facility named {name!r} exists")
        facility.name = name
    if "origin" in changes:
        lat_deg, lon_deg = (body.origin.lat, body.origin.lon) if body.origin else (None, None)
        try:
            move_origin(session, facility, lat_deg, lon_deg)
        except OriginLocked as exc:
            raise _conflict(str(exc)) from None
    for field in _PLAIN_FIELDS:
        if field in changes:
            setattr(facility, field, getattr(body, field))
    if "applications" in changes:
        _set_applications(session, facility.id, body.applications or [])
    session.commit()
    return facility_out(session, facility)


@router.delete(
    "/facilities/{facility_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    responses=error_responses(404, 409, 422),
    summary="Delete a facility and everything in it (operator)",
)
def delete_facility(
    request: Request,
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role(operator=True))],
    session: Annotated[Session, Depends(get_session)],
) -> Response:
    facility = visible_facility(session, principal, facility_id)
    if facility.id == getattr(request.app.state, "default_facility_id", None):
        raise _conflict("the default facility cannot be deleted")
    session.delete(facility)
    session.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)


class TargetCostOut(BaseModel):
    wearer: str = Field(description="walking: walks most of the time (the simulated shift); mostly still: stands "
                                    "~70 % of the time", examples=["walking"])
    target_m: float = Field(examples=[10.0])
    fixes_per_h: float = Field(examples=[48.8])
    p95_m: float = Field(description="real-time 95th percentile error measured on simulated walks", examples=[9.4])
    battery_days: float = Field(examples=[26.0])


class GnssCostOut(BaseModel):
    """What each accuracy target costs with the GNSS interval policy (fusion.gnss_cost: its
    accuracy/energy front, generated by bench/gnss_pareto.py --write-front into fusion/gnss_front.py
    and checked against the code by a test), in days of this facility's badge battery."""

    accuracy_target_m: float = Field(description="the facility's current target", examples=[10.0])
    battery_capacity_mah: float = Field(examples=[1000.0])
    uplinks_per_h: float = Field(description="scheduled uplinks per hour assumed, besides one per fix",
                                 examples=[120.0])
    spreading_factor: int = Field(examples=[7])
    front_seeds: int = Field(description="simulated walks per wearer the front was measured on", examples=[20])
    sensor_profile: str = Field(description="the simulator's sensor profile of those walks", examples=["nominal"])
    targets: list[TargetCostOut]


@router.get(
    "/facilities/{facility_id}/gnss-cost",
    response_model=GnssCostOut,
    responses=error_responses(404, 422),
    summary="What each accuracy target would cost: GNSS fixes per hour, p95 and days of battery",
)
def get_gnss_cost(
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role("admin", "manager"))],
    session: Annotated[Session, Depends(get_session)],
    uplinks_per_h: Annotated[float, Query(gt=0.0, le=3600.0, description="the badges' scheduled uplinks")] = 120.0,
    spreading_factor: Annotated[int, Query(ge=7, le=12)] = 7,
) -> GnssCostOut:
    facility = visible_facility(session, principal, facility_id)
    model = BadgeEnergyModel(battery_mah=facility.battery_capacity_mah)
    return GnssCostOut(
        accuracy_target_m=facility.accuracy_target_m, battery_capacity_mah=facility.battery_capacity_mah,
        uplinks_per_h=uplinks_per_h, spreading_factor=spreading_factor,
        front_seeds=FRONT_SEEDS, sensor_profile=FRONT_PROFILE,
        targets=[TargetCostOut(wearer=c.wearer, target_m=c.target_m, fixes_per_h=c.fixes_per_h, p95_m=c.p95_m,
                               battery_days=c.battery_days)
                 for c in target_costs(model, uplinks_per_h, spreading_factor)],
    )
