"""``/audit``: the access log of location reads, live streams and downlinks (admins: their
facility; operators: all)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, cast

from fastapi import APIRouter, Depends, Query
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.access.audit import AuditAction
from app.access.auth import Principal, facility_scope, require_role
from app.api.deps import AUTH_ERRORS, MAX_ID, FacilityFilter, error_responses, get_session
from app.api.paging import Cursor, PageLimit, filtered_newest_first
from app.api.params import QueryTime
from app.db.models import AuditEntry
from ingest.messages import DEV_EUI_PATTERN

router = APIRouter(tags=["audit"], responses=AUTH_ERRORS)


class AuditOut(BaseModel):
    id: int = Field(examples=[99])
    at: datetime = Field(description="when the access happened")
    key_id: int | None = Field(description="the API key that read (or sent the downlink)", examples=[7])
    facility_id: int | None = Field(description="facility of the data read (null: every facility)", examples=[1])
    action: AuditAction = Field(examples=["track"])
    badge: str | None = Field(default=None, examples=["70b3d57ed0001a2b"])
    range_start: datetime | None = None
    range_end: datetime | None = None
    detail: dict[str, Any] | None = Field(default=None, examples=[{"format": "gpx", "smooth": False}])


class AuditPage(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "items": [{"id": 99, "at": "2026-12-12T05:10:00Z", "key_id": 7, "facility_id": 1, "action": "track",
                   "badge": "70b3d57ed0001a2b", "range_start": "2026-12-11T05:00:00Z",
                   "range_end": "2026-12-12T05:00:00Z", "detail": {"format": "gpx", "smooth": False}}],
        "next_cursor": None,
    }]})

    items: list[AuditOut]
    next_cursor: int | None = Field(description="pass as `cursor` for the next (older) page; null at the end")


@router.get("/audit", response_model=AuditPage, responses=error_responses(404, 422), summary="Audit log, newest first")
def list_audit(
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
    badge: Annotated[str | None, Query(pattern=DEV_EUI_PATTERN)] = None,
    action: Annotated[AuditAction | None, Query(description="what was accessed")] = None,
    key: Annotated[int | None, Query(ge=1, le=MAX_ID, description="only reads by this key")] = None,
    since: Annotated[QueryTime | None, Query()] = None,
    facility: FacilityFilter = None,
    cursor: Cursor = None,
    limit: PageLimit = 100,
) -> AuditPage:
    rows, more = filtered_newest_first(
        session, select(AuditEntry), AuditEntry.id,
        facility=(AuditEntry.facility_id, facility_scope(principal, facility)),
        equal=[(AuditEntry.badge, badge and badge.lower()), (AuditEntry.action, action), (AuditEntry.key_id, key)],
        since=(AuditEntry.at, since), cursor=cursor, limit=limit,
    )
    items = [
        AuditOut(
            id=entry.id, at=entry.at, key_id=entry.key_id, facility_id=entry.facility_id,
            action=cast(AuditAction, entry.action), badge=entry.badge, range_start=entry.range_start,
            range_end=entry.range_end, detail=entry.detail,
        )
        for (entry,) in rows
    ]
    return AuditPage(items=items, next_cursor=items[-1].id if more else None)
