"""``/badges/{dev_eui}/track``: a badge's fused track as GeoJSON, GPX 1.1 or CSV, streamed.

The badge is looked up (404, facility scoping) and the read audited before the first byte is
sent; the points are then read chunk by chunk (``iter_track``) inside the response's
own session, so that a 7-day range never sits in memory whole.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session, sessionmaker

from app.access.audit import record_access
from app.access.auth import Principal, require_role
from app.api.deps import AUTH_ERRORS, error_responses, get_session
from app.api.params import QueryTime, resolve_range
from app.api.routers.badges import READERS, DevEuiPath, find_badge
from app.common.time import rfc3339
from app.db.models import Facility
from app.pipeline.facilities import facility_frame
from app.tracks.chunks import TrackArrays
from app.tracks.export import (
    FILE_SUFFIXES,
    MEDIA_TYPES,
    TrackColumns,
    csv_stream,
    geojson_stream,
    gpx_stream,
)
from app.tracks.reads import SmoothedRange, iter_track, smoothed_range

router = APIRouter(tags=["tracks"], responses=AUTH_ERRORS)

DEFAULT_RANGE = timedelta(hours=24)
MAX_RANGE = timedelta(days=7)


class PointGeometry(BaseModel):
    type: Literal["Point"] = "Point"
    coordinates: list[float] = Field(min_length=2, max_length=2, examples=[[-46.6559, -23.5614]])


class TrackPointProperties(BaseModel):
    time: datetime = Field(examples=["2026-12-12T05:06:24.500Z"])
    accuracy_m: float | None = Field(description="radius of the 95 % circle", examples=[3.2])
    heading_deg: float | None = Field(description="clockwise from north", examples=[87.25])


class TrackFeature(BaseModel):
    type: Literal["Feature"] = "Feature"
    geometry: PointGeometry
    properties: TrackPointProperties


class TrackCollection(BaseModel):
    """A FeatureCollection of the track's points, oldest first (``badge``... are foreign members)."""

    type: Literal["FeatureCollection"] = "FeatureCollection"
    badge: str = Field(examples=["70b3d57ed0001a2b"])
    start: datetime
    end: datetime
    smoothed: bool
    walked_m: float | None = Field(
        default=None,
        description=(
            "smooth=true only: distance walked by the steps ending in (start, end], in hindsight: every step "
            "counted with the step constant the fixes before and after it reveal (RTS-smoothed); null when no "
            "fix placed the badge"
        ),
        examples=[1874.3],
    )
    walked_sigma_m: float | None = Field(
        default=None, description="smooth=true only: standard deviation of walked_m (uncertainty of the step constant)",
        examples=[31.5],
    )
    walked_steps: int | None = Field(default=None, description="smooth=true only: steps counted in walked_m",
                                     examples=[2710])
    walked_basis: Literal["smoothed_step_constant"] | None = Field(
        default=None, description="smooth=true only: how walked_m is computed (docs/api.md, \"Walked distance\")",
    )
    features: list[TrackFeature]


def _smoothed(
    session_factory: sessionmaker[Session], badge_id: int, facility_id: int, start: datetime, end: datetime,
    distance: bool,
) -> SmoothedRange | None:
    """The smoothed track (one array, computed up front) and, with ``distance``, the distance walked;
    None while the facility has no origin (no fix was ever seen, hence no track)."""
    with session_factory() as session:
        facility = session.get(Facility, facility_id)
        frame = facility_frame(facility) if facility is not None else None
        if frame is None:
            return None
        return smoothed_range(session, badge_id, start, end, frame, distance=distance)


def _walked_header(smoothed: SmoothedRange | None) -> str:
    """The GeoJSON foreign members of the walked distance (smooth=true); null figures while no
    fix placed the badge."""
    walked, sigma, steps = "null", "null", 0
    if smoothed is not None:
        steps = smoothed.steps
        if smoothed.walked_m is not None and smoothed.walked_sigma_m is not None:
            walked, sigma = f"{smoothed.walked_m:.1f}", f"{smoothed.walked_sigma_m:.1f}"
    return (f'"walked_m":{walked},"walked_sigma_m":{sigma},"walked_steps":{steps},'
            '"walked_basis":"smoothed_step_constant",')


# Stored chunks hold one uplink each (~60 points); formatting pays a fixed cost per batch, so
# consecutive chunks are merged into batches of about this many points first (~20 % faster).
BATCH_POINTS = 4096


def _stored_chunks(
    session_factory: sessionmaker[Session], badge_id: int, start: datetime, end: datetime
) -> Iterator[TrackColumns]:
    with session_factory() as session:
        pending: list[TrackArrays] = []
        count = 0
        for chunk in iter_track(session, badge_id, start, end):
            pending.append(chunk)
            count += len(chunk)
            if count >= BATCH_POINTS:
                yield TrackArrays.concat(pending)
                pending, count = [], 0
        if pending:
            yield TrackArrays.concat(pending)


def _primed(body: Iterator[bytes]) -> Iterator[bytes]:
    """Produce the first piece now, so that a failure to read surfaces as an HTTP error status
    instead of a truncated 200 stream (after the status line is sent, nothing can be corrected)."""
    first = next(body, b"")

    def stream() -> Iterator[bytes]:
        yield first
        yield from body

    return stream()


TRACK_EXAMPLE = {
    "type": "FeatureCollection",
    "badge": "70b3d57ed0001a2b",
    "start": "2026-12-11T05:00:00Z",
    "end": "2026-12-12T05:00:00Z",
    "smoothed": False,
    "features": [
        {
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [-46.6559, -23.5614]},
            "properties": {"time": "2026-12-11T08:00:00.500Z", "accuracy_m": 3.2, "heading_deg": 87.25},
        }
    ],
}


@router.get(
    "/badges/{dev_eui}/track",
    summary="A badge's fused track (GeoJSON, GPX 1.1 or CSV)",
    response_model=TrackCollection,
    responses={
        200: {
            "description": "The track points in [start, end), oldest first.",
            "content": {
                "application/geo+json": {
                    "schema": {"$ref": "#/components/schemas/TrackCollection"},
                    "example": TRACK_EXAMPLE,
                },
                "application/gpx+xml": {"schema": {"type": "string"}},
                "text/csv": {
                    "schema": {"type": "string"},
                    "example": (
                        "time,lat,lon,accuracy_m,heading_deg\n"
                        "2026-12-11T08:00:00.500Z,-23.5614000,-46.6559000,3.20,87.25\n"
                    ),
                },
            },
        },
        **error_responses(400, 404, 422),
    },
    response_class=StreamingResponse,
)
def get_track(
    request: Request,
    dev_eui: DevEuiPath,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    start: Annotated[QueryTime | None, Query(description="RFC 3339; default end - 24 h")] = None,
    end: Annotated[QueryTime | None, Query(description="RFC 3339; default now")] = None,
    smooth: Annotated[bool, Query(description="fixed-interval (RTS) smoothed track instead of real-time")] = False,
    format: Annotated[Literal["geojson", "gpx", "csv"], Query(description="output format")] = "geojson",
) -> StreamingResponse:
    range_start, range_end = resolve_range(start, end, default=DEFAULT_RANGE, maximum=MAX_RANGE)
    badge = find_badge(session, principal, dev_eui)
    badge_id, facility_id, dev_eui_lower = badge.id, badge.facility_id, badge.dev_eui
    label = badge.display_name or dev_eui_lower
    session.close()  # the stream below uses a session of its own, for as long as it runs

    session_factory: sessionmaker[Session] = request.app.state.session_factory
    record_access(
        session_factory, principal, action="track", facility_id=facility_id, badge=dev_eui_lower,
        range_start=range_start, range_end=range_end, detail={"format": format, "smooth": smooth},
    )
    smoothed: SmoothedRange | None = None
    chunks: Iterator[TrackColumns]
    if smooth:
        # the walked distance is a second replay: only the GeoJSON carries it (GPX and CSV are points)
        smoothed = _smoothed(session_factory, badge_id, facility_id, range_start, range_end, format == "geojson")
        chunks = iter([smoothed.points] if smoothed is not None else [])
    else:
        chunks = _stored_chunks(session_factory, badge_id, range_start, range_end)
    start_text, end_text = rfc3339(range_start), rfc3339(range_end)
    if format == "geojson":
        header = (
            f'"badge":{json.dumps(dev_eui_lower)},"start":"{start_text}","end":"{end_text}",'
            f'"smoothed":{"true" if smooth else "false"},'
        )
        if smooth:
            header += _walked_header(smoothed)
        body = geojson_stream(chunks, header=header)
    elif format == "gpx":
        body = gpx_stream(
            chunks, name=label,
            description=f"badge {dev_eui_lower}, {start_text} to {end_text}{', smoothed' if smooth else ''}",
            created=rfc3339(datetime.now(UTC)) or "",
        )
    else:
        body = csv_stream(chunks)
    headers = {}
    if format != "geojson":
        stamp = range_start.strftime("%Y%m%dT%H%M%SZ")
        headers["Content-Disposition"] = f'attachment; filename="{dev_eui_lower}-{stamp}.{FILE_SUFFIXES[format]}"'
    return StreamingResponse(_primed(body), media_type=MEDIA_TYPES[format], headers=headers)
