"""``/geofences``: restricted, permitted and muster zones of a facility (admins write, managers read).

The geometry is a GeoJSON Polygon (``[lon, lat]`` rings, holes allowed), validated strictly by
``parse_polygon``: a polygon that breaks a rule is a 422 naming the rule.
Every write bumps the facility's ``geofence_version`` in the same transaction, which is how the
ingest's fence cache learns of it; a change of geometry or kind forgets
the badges' inside/outside state for that fence, so the next point of each badge establishes it
afresh against the new zone (raising an alert if the badge is then in the alarming state).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Query, status
from pydantic import BaseModel, ConfigDict, Field, field_validator
from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from app.access.auth import Principal, facility_scope, require_role
from app.alerts.geometry import GeometryError, parse_polygon
from app.api.deps import AUTH_ERRORS, MAX_ID, FacilityFilter, Text, error_responses, get_session
from app.api.paging import ListLimit, ListOffset
from app.api.routers.facilities import visible_facility
from app.db.models import BadgeGeofenceState, Facility, Geofence

router = APIRouter(tags=["geofences"], responses=AUTH_ERRORS)

READERS = ("manager", "admin")
WRITERS = ("admin",)

GeofenceId = Annotated[int, Path(ge=1, le=MAX_ID, description="geofence id")]
Kind = Literal["restricted", "permitted", "muster"]

_EXAMPLE_GEOMETRY: dict[str, Any] = {
    "type": "Polygon",
    "coordinates": [[[-48.5190, -27.6010], [-48.5180, -27.6010], [-48.5180, -27.6000],
                     [-48.5190, -27.6000], [-48.5190, -27.6010]]],
}


class GeofenceIn(BaseModel):
    """A zone: ``restricted`` (entering it alerts), ``permitted`` (leaving it alerts) or ``muster``
    (an assembly point: no alert, a badge inside it is safe during an evacuation)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"name": "crane 4 swing area", "kind": "restricted", "geometry": _EXAMPLE_GEOMETRY}]})

    name: Text = Field(min_length=1, max_length=200)
    kind: Kind
    geometry: dict[str, Any] = Field(
        description="GeoJSON Polygon: [lon, lat] rings, the first the outline, the others holes; closed, "
                    ">= 4 positions each, no self-intersection, at most 2000 positions and 50 km across"
    )
    facility_id: int | None = Field(default=None, ge=1, le=MAX_ID,
                                    description="operators: the zone's facility (admins: their own, may be omitted)")

    @field_validator("name")
    @classmethod
    def _name_not_blank(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("name must not be blank")
        return value.strip()

    @field_validator("geometry")
    @classmethod
    def _polygon(cls, value: dict[str, Any]) -> dict[str, Any]:
        try:
            parse_polygon(value)
        except GeometryError as exc:
            raise ValueError(f"invalid polygon: {exc}") from None
        return value


class GeofenceOut(BaseModel):
    id: int = Field(examples=[3])
    facility_id: int = Field(examples=[1])
    name: str = Field(examples=["crane 4 swing area"])
    kind: Kind
    geometry: dict[str, Any] = Field(examples=[_EXAMPLE_GEOMETRY])
    created_at: datetime
    updated_at: datetime


def geofence_out(fence: Geofence) -> GeofenceOut:
    return GeofenceOut(id=fence.id, facility_id=fence.facility_id, name=fence.name, kind=fence.kind,  # type: ignore[arg-type]
                       geometry=fence.geometry, created_at=fence.created_at,
                       updated_at=fence.updated_at)


def _visible(session: Session, principal: Principal, geofence_id: int) -> Geofence:
    fence = session.get(Geofence, geofence_id)
    scope = facility_scope(principal)
    if fence is None or (scope is not None and fence.facility_id != scope):
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="geofence not found")
    return fence


def _bump_version(session: Session, facility_id: int) -> None:
    session.execute(update(Facility).where(Facility.id == facility_id)
                    .values(geofence_version=Facility.geofence_version + 1))


def _geometry(body: GeofenceIn) -> dict[str, Any]:
    """The stored form: the rings as given, each position as [lon, lat] floats (an altitude,
    allowed by GeoJSON, is dropped: zones are 2-D)."""
    return {"type": "Polygon",
            "coordinates": [[[float(p[0]), float(p[1])] for p in ring] for ring in body.geometry["coordinates"]]}


@router.get("/geofences", response_model=list[GeofenceOut], responses=error_responses(404, 422),
            summary="List the geofences of a facility")
def list_geofences(
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    facility: FacilityFilter = None,
    kind: Annotated[Kind | None, Query()] = None,
    limit: ListLimit = 1000,
    offset: ListOffset = 0,
) -> list[GeofenceOut]:
    query = select(Geofence).order_by(Geofence.id).limit(limit).offset(offset)
    scope = facility_scope(principal, facility)
    if scope is not None:
        query = query.where(Geofence.facility_id == scope)
    if kind is not None:
        query = query.where(Geofence.kind == kind)
    return [geofence_out(fence) for fence in session.scalars(query)]


@router.post("/geofences", response_model=GeofenceOut, status_code=status.HTTP_201_CREATED,
             responses=error_responses(400, 404, 422), summary="Create a geofence")
def create_geofence(
    body: GeofenceIn,
    principal: Annotated[Principal, Depends(require_role(*WRITERS))],
    session: Annotated[Session, Depends(get_session)],
) -> GeofenceOut:
    if principal.is_operator and body.facility_id is None:
        raise HTTPException(status_code=status.HTTP_400_BAD_REQUEST, detail="operators must give facility_id")
    facility_id = facility_scope(principal, body.facility_id) if body.facility_id is not None else principal.facility_id
    assert facility_id is not None
    visible_facility(session, principal, facility_id)  # 404: unknown, or another facility's key
    now = datetime.now(UTC)
    fence = Geofence(facility_id=facility_id, name=body.name, kind=body.kind, geometry=_geometry(body),
                     created_at=now, updated_at=now)
    session.add(fence)
    _bump_version(session, facility_id)
    session.commit()
    return geofence_out(fence)


@router.get("/geofences/{geofence_id}", response_model=GeofenceOut, responses=error_responses(404, 422),
            summary="One geofence")
def get_geofence(
    geofence_id: GeofenceId,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
) -> GeofenceOut:
    return geofence_out(_visible(session, principal, geofence_id))


@router.put("/geofences/{geofence_id}", response_model=GeofenceOut, responses=error_responses(400, 404, 422),
            summary="Replace a geofence's name, kind and geometry")
def replace_geofence(
    geofence_id: GeofenceId,
    body: GeofenceIn,
    principal: Annotated[Principal, Depends(require_role(*WRITERS))],
    session: Annotated[Session, Depends(get_session)],
) -> GeofenceOut:
    fence = _visible(session, principal, geofence_id)
    if body.facility_id is not None and body.facility_id != fence.facility_id:
        raise HTTPException(status_code=status.HTTP_400_BAD_REQUEST,
                            detail="a geofence cannot move to another facility")
    geometry = _geometry(body)
    if geometry != fence.geometry or body.kind != fence.kind:
        session.execute(delete(BadgeGeofenceState).where(BadgeGeofenceState.geofence_id == fence.id))
    fence.name, fence.kind, fence.geometry = body.name, body.kind, geometry
    fence.updated_at = datetime.now(UTC)
    _bump_version(session, fence.facility_id)
    session.commit()
    return geofence_out(fence)


@router.delete("/geofences/{geofence_id}", response_model=GeofenceOut, responses=error_responses(404, 422),
               summary="Delete a geofence (its alerts stay, with geofence null)")
def delete_geofence(
    geofence_id: GeofenceId,
    principal: Annotated[Principal, Depends(require_role(*WRITERS))],
    session: Annotated[Session, Depends(get_session)],
) -> GeofenceOut:
    fence = _visible(session, principal, geofence_id)
    out = geofence_out(fence)
    session.execute(delete(BadgeGeofenceState).where(BadgeGeofenceState.geofence_id == fence.id))
    session.delete(fence)
    _bump_version(session, fence.facility_id)
    session.commit()
    return out
