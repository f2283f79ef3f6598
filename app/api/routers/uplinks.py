"""``/uplinks``: the raw uplink archive of a facility, to inspect payloads and decode errors."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Request
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from app.access.audit import record_access_per_facility
from app.access.auth import Principal, facility_scope, require_role
from app.api.deps import AUTH_ERRORS, FacilityFilter, error_responses, get_session
from app.api.paging import Cursor, PageLimit, filtered_newest_first
from app.api.params import QueryTime
from app.db.models import Badge, Uplink
from ingest.messages import DEV_EUI_PATTERN

router = APIRouter(tags=["uplinks"], responses=AUTH_ERRORS)

# The raw archive is operational data (payloads, network metadata): admins and operators.
UPLINK_READERS = ("admin",)


class UplinkOut(BaseModel):
    id: int = Field(examples=[1234])
    badge: str = Field(examples=["70b3d57ed0001a2b"])
    facility_id: int = Field(examples=[1])
    network: str = Field(examples=["ttn"])
    received_at: datetime
    f_cnt: int | None = Field(default=None, examples=[42])
    f_port: int | None = Field(default=None, examples=[1])
    payload_hex: str = Field(examples=["01a2b3c4"])
    status: str = Field(description="processed | decode_error | ignored | late | conflict (the DevEUI is a badge of "
                                    "another facility: archived here, processed into nothing) | simulated (the "
                                    "network server's simulated uplink, archived apart)",
                        examples=["decode_error"])
    simulated: bool = Field(default=False, description="the network server marked it simulated (not a radio uplink)")
    error: str | None = Field(default=None, examples=["segment count exceeds payload length"])
    t0: datetime | None = Field(default=None, description="badge time of the first segment, when decoded")


class UplinkPage(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "items": [{"id": 1234, "badge": "70b3d57ed0001a2b", "facility_id": 1, "network": "ttn",
                   "received_at": "2026-12-12T05:06:30.120Z", "f_cnt": 42, "f_port": 1, "payload_hex": "ff00",
                   "status": "decode_error", "error": "payload shorter than the 6-byte header (2 bytes)",
                   "t0": None}],
        "next_cursor": 1234,
    }]})

    items: list[UplinkOut]
    next_cursor: int | None = Field(description="pass as `cursor` for the next (older) page; null at the end")


@router.get(
    "/uplinks",
    response_model=UplinkPage,
    responses=error_responses(404, 422),
    summary="Raw uplinks and decode errors, newest first",
)
def list_uplinks(
    request: Request,
    principal: Annotated[Principal, Depends(require_role(*UPLINK_READERS))],
    session: Annotated[Session, Depends(get_session)],
    badge: Annotated[str | None, Query(pattern=DEV_EUI_PATTERN, description="DevEUI")] = None,
    status: Annotated[
        Literal["processed", "decode_error", "ignored", "late", "conflict", "simulated"] | None, Query()
    ] = None,
    since: Annotated[QueryTime | None, Query(description="received at or after (RFC 3339)")] = None,
    facility: FacilityFilter = None,
    cursor: Cursor = None,
    limit: PageLimit = 100,
) -> UplinkPage:
    # A conflict has no badge (of this facility): its row names the DevEUI.
    query = select(Uplink, func.coalesce(Badge.dev_eui, Uplink.dev_eui)).outerjoin(Badge, Badge.id == Uplink.badge_id)
    if badge is not None:
        query = query.where(or_(Badge.dev_eui == badge.lower(), Uplink.dev_eui == badge.lower()))
    scope = facility_scope(principal, facility)
    rows, more = filtered_newest_first(
        session, query, Uplink.id, facility=(Uplink.facility_id, scope), equal=[(Uplink.status, status)],
        since=(Uplink.received_at, since), cursor=cursor, limit=limit,
    )
    items = [
        UplinkOut(
            id=uplink.id,
            badge=dev_eui,
            facility_id=uplink.facility_id,
            network=uplink.network,
            received_at=uplink.received_at,
            f_cnt=uplink.f_cnt,
            f_port=uplink.f_port,
            payload_hex=bytes(uplink.payload).hex(),
            status=uplink.status,
            simulated=uplink.raw.get("simulated") is True,
            error=uplink.error,
            t0=datetime.fromtimestamp(uplink.t0, UTC) if uplink.t0 is not None else None,
        )
        for uplink, dev_eui in rows
    ]
    # Payloads hold the badges' GNSS fixes: a location read.
    record_access_per_facility(request.app.state.session_factory, principal, action="uplinks",
                               facility_ids=(item.facility_id for item in items), scope=scope, counted="uplinks")
    return UplinkPage(items=items, next_cursor=items[-1].id if more else None)
