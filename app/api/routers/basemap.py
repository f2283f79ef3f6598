"""``/facilities/{id}/basemap`` and ``/facilities/{id}/site-plan``: what the control room draws
under a facility's badges.

A tile server (an XYZ URL template with its attribution: the site's own, or public tiles where
the control room has internet) and/or a site plan: a PNG or JPEG stored in the database and
georeferenced by its south-west and north-east corners (north up). With neither, the map is a
plain background and works offline. Admins write, managers read.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, status
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field, field_validator
from sqlalchemy.orm import Session

from app.access.auth import Principal, require_role
from app.api.deps import error_responses, get_session
from app.api.routers.facilities import FacilityId, visible_facility
from app.db.models import FacilityBasemap

router = APIRouter(tags=["facilities"])

READERS = ("manager", "admin")
MAX_PLAN_BYTES = 8 * 1024 * 1024
MAX_PLAN_SPAN_DEG = 0.5  # ~50 km: a site, not a country
# The file's own first bytes decide its type, not the header the client sent.
PLAN_SIGNATURES = {"image/png": b"\x89PNG\r\n\x1a\n", "image/jpeg": b"\xff\xd8\xff"}


class SitePlanOut(BaseModel):
    content_type: str
    bytes: int
    south: float
    west: float
    north: float
    east: float
    updated_at: datetime


class BasemapIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    tile_url: str | None = Field(default=None, max_length=2000,
                                 examples=["https://tiles.site.example/{z}/{x}/{y}.png"],
                                 description="XYZ template with {z}, {x} and {y}; null: no tiles")
    tile_attribution: str | None = Field(default=None, max_length=500, examples=["© site survey 2026"])

    @field_validator("tile_url")
    @classmethod
    def _template(cls, value: str | None) -> str | None:
        if value is None:
            return None
        if not value.startswith(("https://", "http://")):
            raise ValueError("tile_url must be an http(s) URL")
        missing = [part for part in ("{z}", "{x}", "{y}") if part not in value]
        if missing:
            raise ValueError(f"tile_url must contain {', '.join(missing)}")
        return value


class BasemapOut(BasemapIn):
    site_plan: SitePlanOut | None


def _basemap_out(row: FacilityBasemap | None) -> BasemapOut:
    if row is None:
        return BasemapOut(site_plan=None)
    plan = None
    corners = (row.plan_south, row.plan_west, row.plan_north, row.plan_east)
    if row.plan_image is not None and row.plan_content_type is not None and None not in corners:
        south, west, north, east = (float(c or 0.0) for c in corners)
        plan = SitePlanOut(content_type=row.plan_content_type, bytes=len(row.plan_image), south=south, west=west,
                           north=north, east=east, updated_at=row.updated_at)
    return BasemapOut(tile_url=row.tile_url, tile_attribution=row.tile_attribution, site_plan=plan)


def _row(session: Session, facility_id: int) -> FacilityBasemap:
    row = session.get(FacilityBasemap, facility_id)
    if row is None:
        row = FacilityBasemap(facility_id=facility_id, updated_at=datetime.now(UTC))
        session.add(row)
    return row


@router.get("/facilities/{facility_id}/basemap", response_model=BasemapOut,
            responses=error_responses(401, 403, 404, 422), summary="A facility's basemap: tile server and site plan")
def get_basemap(
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
) -> BasemapOut:
    visible_facility(session, principal, facility_id)
    return _basemap_out(session.get(FacilityBasemap, facility_id))


@router.put("/facilities/{facility_id}/basemap", response_model=BasemapOut,
            responses=error_responses(401, 403, 404, 422),
            summary="Set a facility's tile server (the site plan is uploaded on its own)")
def put_basemap(
    facility_id: FacilityId,
    body: BasemapIn,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> BasemapOut:
    visible_facility(session, principal, facility_id)
    row = _row(session, facility_id)
    row.tile_url, row.tile_attribution = body.tile_url, body.tile_attribution
    row.updated_at = datetime.now(UTC)
    session.commit()
    return _basemap_out(row)


def _with_plan(session: Session, principal: Principal, facility_id: int) -> FacilityBasemap:
    """The facility's basemap row, 404 unless it has a site plan."""
    visible_facility(session, principal, facility_id)
    row = session.get(FacilityBasemap, facility_id)
    if row is None or row.plan_image is None or row.plan_content_type is None:
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="no site plan")
    return row


def _check_corners(south: float, west: float, north: float, east: float) -> None:
    if not (south < north and west < east):
        raise HTTPException(status_code=status.HTTP_400_BAD_REQUEST,
                            detail="corners must have south < north and west < east")
    if north - south > MAX_PLAN_SPAN_DEG or east - west > MAX_PLAN_SPAN_DEG:
        raise HTTPException(status_code=status.HTTP_400_BAD_REQUEST,
                            detail=f"a site plan spans at most {MAX_PLAN_SPAN_DEG} degrees each way")


Latitude = Annotated[float, Query(ge=-90.0, le=90.0)]
Longitude = Annotated[float, Query(ge=-180.0, le=180.0)]


@router.put("/facilities/{facility_id}/site-plan", response_model=BasemapOut,
            responses=error_responses(400, 401, 403, 404, 413, 415, 422),
            openapi_extra={"requestBody": {"required": True, "content": {
                "image/png": {"schema": {"type": "string", "format": "binary"}},
                "image/jpeg": {"schema": {"type": "string", "format": "binary"}}}}},
            summary="Upload a facility's site plan (PNG or JPEG, north up) with its corners")
def put_site_plan(
    request: Request,
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
    south: Latitude,
    west: Longitude,
    north: Latitude,
    east: Longitude,
    image: Annotated[bytes, Body(include_in_schema=False)] = b"",
) -> BasemapOut:
    visible_facility(session, principal, facility_id)
    _check_corners(south, west, north, east)
    if len(image) > MAX_PLAN_BYTES:
        raise HTTPException(status_code=status.HTTP_413_CONTENT_TOO_LARGE,
                            detail=f"a site plan is at most {MAX_PLAN_BYTES} bytes")
    content_type = next((kind for kind, magic in PLAN_SIGNATURES.items() if image.startswith(magic)), None)
    if content_type is None:
        raise HTTPException(status_code=status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
                            detail="a site plan is a PNG or JPEG file (the request body, not a form)")
    row = _row(session, facility_id)
    row.plan_image, row.plan_content_type = image, content_type
    row.plan_south, row.plan_west, row.plan_north, row.plan_east = south, west, north, east
    row.updated_at = datetime.now(UTC)
    session.commit()
    return _basemap_out(row)


@router.get("/facilities/{facility_id}/site-plan", response_class=Response, responses={
    200: {"content": {"image/png": {}, "image/jpeg": {}}, "description": "the image as uploaded"},
    **error_responses(401, 403, 404, 422)}, summary="A facility's site plan image")
def get_site_plan(
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
) -> Response:
    row = _with_plan(session, principal, facility_id)
    assert row.plan_image is not None and row.plan_content_type is not None
    return Response(row.plan_image, media_type=row.plan_content_type, headers={"Cache-Control": "private, max-age=60"})


@router.delete("/facilities/{facility_id}/site-plan", status_code=status.HTTP_204_NO_CONTENT,
               responses=error_responses(401, 403, 404, 422), summary="Remove a facility's site plan")
def delete_site_plan(
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> Response:
    row = _with_plan(session, principal, facility_id)
    row.plan_image = row.plan_content_type = None
    row.plan_south = row.plan_west = row.plan_north = row.plan_east = None
    row.updated_at = datetime.now(UTC)
    session.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
