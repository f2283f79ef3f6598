"""``/positions``: where every badge of a facility was at an instant ("who was here at 14:05")."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from app.access.audit import record_access_per_facility
from app.access.auth import Principal, facility_scope, require_role
from app.api.deps import AUTH_ERRORS, FacilityFilter, error_responses, get_session
from app.api.params import QueryTime, bad_request
from app.api.routers.badges import READERS
from app.tracks.reads import positions_at

router = APIRouter(tags=["positions"], responses=AUTH_ERRORS)


class BadgePositionOut(BaseModel):
    badge: str = Field(examples=["70b3d57ed0001a2b"])
    facility_id: int = Field(examples=[1])
    time: datetime = Field(description="badge time of the position", examples=["2026-12-12T14:04:58.500Z"])
    lat: float = Field(examples=[-23.5614])
    lon: float = Field(examples=[-46.6559])
    accuracy_m: float | None = Field(default=None, examples=[3.4])
    heading_deg: float | None = Field(default=None, examples=[181.0])


class PositionsOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "at": "2026-12-12T14:05:00Z", "bbox": [-46.66, -23.57, -46.65, -23.56],
        "positions": [{"badge": "70b3d57ed0001a2b", "facility_id": 1, "time": "2026-12-12T14:04:58.500Z",
                       "lat": -23.5614, "lon": -46.6559, "accuracy_m": 3.4, "heading_deg": 181.0}],
    }]})

    at: datetime | None = Field(description="the instant asked for; null = latest positions")
    bbox: list[float] | None = Field(default=None, examples=[[-46.66, -23.57, -46.65, -23.56]])
    positions: list[BadgePositionOut]


def parse_bbox(text: str | None) -> tuple[float, float, float, float] | None:
    """``min_lon,min_lat,max_lon,max_lat`` (GeoJSON order); 400 when malformed or out of range."""
    if text is None or text == "":
        return None
    parts = text.split(",")
    if len(parts) != 4:
        raise bad_request("bbox must be min_lon,min_lat,max_lon,max_lat")
    try:
        min_lon, min_lat, max_lon, max_lat = (float(part) for part in parts)
    except ValueError:
        raise bad_request("bbox values must be numbers") from None
    values = (min_lon, min_lat, max_lon, max_lat)
    if not all(abs(value) < float("inf") for value in values):
        raise bad_request("bbox values must be finite")
    if not (-180.0 <= min_lon <= max_lon <= 180.0 and -90.0 <= min_lat <= max_lat <= 90.0):
        raise bad_request("bbox out of range or min greater than max")
    return values


@router.get(
    "/positions",
    response_model=PositionsOut,
    responses=error_responses(400, 404, 422),
    summary="Positions of all badges at an instant (latest when `at` is absent)",
)
def get_positions(
    request: Request,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    bbox: Annotated[
        str | None, Query(description="min_lon,min_lat,max_lon,max_lat", examples=["-46.66,-23.57,-46.65,-23.56"])
    ] = None,
    at: Annotated[QueryTime | None, Query(description="RFC 3339 instant; default: latest")] = None,
    facility: FacilityFilter = None,
) -> PositionsOut:
    box = parse_bbox(bbox)
    scope = facility_scope(principal, facility)
    positions = [
        BadgePositionOut(
            badge=item.dev_eui, facility_id=item.facility_id, time=item.time,
            lat=item.lat, lon=item.lon, accuracy_m=item.accuracy_m, heading_deg=item.heading_deg,
        )
        for item in positions_at(session, scope, at, box)
    ]
    session.close()
    record_access_per_facility(
        request.app.state.session_factory, principal, action="positions",
        facility_ids=(position.facility_id for position in positions), scope=scope,
        range_start=at, range_end=at, detail={"bbox": list(box) if box else None, "latest": at is None},
    )
    return PositionsOut(at=at, bbox=list(box) if box else None, positions=positions)
