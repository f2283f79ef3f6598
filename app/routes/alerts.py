"""``GET /api/v1/alerts``: the alerts of a facility, newest first (keyset paging on the id, the
order alerts were raised in, like the other growing archives)."""

from __future__ import annotations

from typing import Annotated, Literal, get_args

from fastapi import APIRouter, Depends, Query
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.alerts.records import ALERT_TYPES, AlertOut
from app.auth import Principal, facility_scope, require_role
from app.db.models import Alert, Badge
from app.routes.badges import DEV_EUI_PATTERN
from app.routes.deps import AUTH_ERRORS, FacilityFilter, error_responses, get_session
from app.routes.paging import Cursor, PageLimit, newest_first
from app.routes.timeutil import QueryTime, as_utc

router = APIRouter(tags=["alerts"], responses=AUTH_ERRORS)

READERS = ("manager", "admin")
AlertType = Literal["geofence_enter", "geofence_exit", "panic", "low_battery", "offline", "back_online"]
assert get_args(AlertType) == ALERT_TYPES  # one list of types (app.alerts.records)


class AlertPage(BaseModel):
    items: list[AlertOut]
    next_cursor: int | None = Field(description="pass as `cursor` for the next (older) page; null at the end")


@router.get("/alerts", response_model=AlertPage, responses=error_responses(404, 422),
            summary="Alerts, newest first")
def list_alerts(
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    badge: Annotated[str | None, Query(pattern=DEV_EUI_PATTERN, description="DevEUI")] = None,
    type: Annotated[AlertType | None, Query(description="alert type")] = None,  # noqa: A002 - CONTRACT name
    since: Annotated[QueryTime | None, Query(description="happened (badge time) at or after, RFC 3339")] = None,
    facility: FacilityFilter = None,
    cursor: Cursor = None,
    limit: PageLimit = 100,
) -> AlertPage:
    query = select(Alert, Badge.dev_eui).join(Badge, Badge.id == Alert.badge_id)
    scope = facility_scope(principal, facility)
    if scope is not None:
        query = query.where(Alert.facility_id == scope)
    if badge is not None:
        query = query.where(Badge.dev_eui == badge.lower())
    if type is not None:
        query = query.where(Alert.type == type)
    if since is not None:
        query = query.where(Alert.time >= as_utc(since))
    rows, more = newest_first(session, query, Alert.id, cursor=cursor, limit=limit)
    items = [
        AlertOut(id=alert.id, type=alert.type, badge=dev_eui, facility_id=alert.facility_id,
                 geofence=alert.geofence_id, time=as_utc(alert.time), created_at=as_utc(alert.created_at),
                 details=alert.details)
        for alert, dev_eui in rows
    ]
    return AlertPage(items=items, next_cursor=items[-1].id if more else None)
