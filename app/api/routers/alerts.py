"""``GET /api/v1/alerts``: the alerts of a facility, newest first (keyset paging on the id, the
order alerts were raised in, like the other growing archives); ``POST /api/v1/alerts/{id}/ack``:
someone took charge of one, and for a panic the wearer is told so (protocol 0x04 code 4)."""

from __future__ import annotations

import logging
from datetime import UTC, datetime
from typing import Annotated, Literal, get_args

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, status
from pydantic import BaseModel, Field
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.access.audit import record_access, record_access_per_facility
from app.access.auth import Principal, facility_scope, require_role
from app.alerts.records import ALERT_TYPES, PANIC, AlertOut
from app.api.deps import AUTH_ERRORS, FacilityFilter, downlink_sender, error_responses, get_session
from app.api.paging import Cursor, PageLimit, filtered_newest_first
from app.api.params import QueryTime
from app.db.models import Alert, Badge
from app.notify.downlinks import DownlinkError, DownlinkRoute, DownlinkSender
from ingest.codec import Alert as AlertCommand
from ingest.codec import AlertCode, command_to_json, encode_downlink
from ingest.messages import DEV_EUI_PATTERN

log = logging.getLogger(__name__)

router = APIRouter(tags=["alerts"], responses=AUTH_ERRORS)

READERS = ("manager", "admin")
ACKNOWLEDGERS = ("admin",)  # managers only read (CONTRACT); taking charge is an action
AlertType = Literal["geofence_enter", "geofence_exit", "panic", "low_battery", "offline", "back_online", "no_motion"]
assert get_args(AlertType) == ALERT_TYPES  # one list of types


class AlertPage(BaseModel):
    items: list[AlertOut]
    next_cursor: int | None = Field(description="pass as `cursor` for the next (older) page; null at the end")


@router.get("/alerts", response_model=AlertPage, responses=error_responses(404, 422),
            summary="Alerts, newest first")
def list_alerts(
    request: Request,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    badge: Annotated[str | None, Query(pattern=DEV_EUI_PATTERN, description="DevEUI")] = None,
    type: Annotated[AlertType | None, Query(description="alert type")] = None,  # noqa: A002 - CONTRACT name
    since: Annotated[QueryTime | None, Query(description="happened (badge time) at or after, RFC 3339")] = None,
    acknowledged: Annotated[bool | None, Query(description="only acknowledged (true) or open (false) alerts")] = None,
    facility: FacilityFilter = None,
    cursor: Cursor = None,
    limit: PageLimit = 100,
) -> AlertPage:
    query = select(Alert, Badge.dev_eui).join(Badge, Badge.id == Alert.badge_id)
    if acknowledged is not None:
        query = query.where(Alert.acknowledged_at.is_not(None) if acknowledged else Alert.acknowledged_at.is_(None))
    scope = facility_scope(principal, facility)
    rows, more = filtered_newest_first(
        session, query, Alert.id, facility=(Alert.facility_id, scope),
        equal=[(Badge.dev_eui, badge and badge.lower()), (Alert.type, type)], since=(Alert.time, since),
        cursor=cursor, limit=limit,
    )
    items = [AlertOut.of_row(alert, dev_eui) for alert, dev_eui in rows]
    # Alerts carry the wearer's position when they were raised (details): a location read.
    record_access_per_facility(request.app.state.session_factory, principal, action="alerts",
                               facility_ids=(item.facility_id for item in items), scope=scope, counted="alerts")
    return AlertPage(items=items, next_cursor=items[-1].id if more else None)


class AcknowledgedAlert(AlertOut):
    wearer_notified: bool | None = Field(
        description="panic only: whether the 'panic acknowledged' downlink (0x04 code 4) reached the network "
                    "server's queue (the badge gets it after its next uplink); null for other types")
    wearer_error: str | None = Field(default=None, description="why the wearer could not be told, if not")


@router.post("/alerts/{alert_id}/ack", response_model=AcknowledgedAlert, responses=error_responses(404, 409, 422),
             summary="Acknowledge an alert (a panic also tells the wearer)")
def acknowledge_alert(
    request: Request,
    alert_id: Annotated[int, Path(ge=1, le=2**63 - 1)],
    principal: Annotated[Principal, Depends(require_role(*ACKNOWLEDGERS))],
    session: Annotated[Session, Depends(get_session)],
    sender: Annotated[DownlinkSender, Depends(downlink_sender)],
) -> AcknowledgedAlert:
    """Records who took charge of the alert, once: a second acknowledgement is 409 with the first
    one's time and key, so two people in a control room never both think the other has it. The
    row is locked while it is decided. For a panic the wearer's badge is then told (command 0x04,
    code 4) through its downlink route; that is best effort and reported, never an error, since
    the acknowledgement itself is committed by then."""
    found = session.execute(
        select(Alert, Badge).join(Badge, Badge.id == Alert.badge_id).where(Alert.id == alert_id)
    ).one_or_none()
    scope = facility_scope(principal)
    if found is None or (scope is not None and found[0].facility_id != scope):
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="alert not found")
    alert, badge = found
    # Compare-and-set: of two concurrent acknowledgements exactly one changes the row (both
    # backends, no reliance on row locks SQLite does not have).
    taken = session.execute(
        update(Alert).where(Alert.id == alert_id, Alert.acknowledged_at.is_(None))
        .values(acknowledged_at=datetime.now(UTC), acknowledged_key_id=principal.key_id)
    )
    if taken.rowcount != 1:  # type: ignore[attr-defined]  # CursorResult of an UPDATE
        session.rollback()
        current = session.get(Alert, alert_id)
        if current is None or current.acknowledged_at is None:  # deleted (retention) meanwhile
            raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="alert not found")
        raise HTTPException(status_code=status.HTTP_409_CONFLICT,
                            detail=f"alert already acknowledged at {current.acknowledged_at.isoformat()} "
                                   f"by key {current.acknowledged_key_id}")
    session.refresh(alert)
    out = AlertOut.of_row(alert, badge.dev_eui)
    route = DownlinkRoute.from_badge(badge) if alert.type == PANIC else None
    session.commit()
    session.close()  # do not hold a pooled connection while waiting on the network server
    # The answer is the alert, its position included.
    record_access(request.app.state.session_factory, principal, action="alerts", facility_id=out.facility_id,
                  badge=out.badge, detail={"alert_id": alert_id})
    if route is None:
        return AcknowledgedAlert(**out.model_dump(), wearer_notified=None)
    command = AlertCommand(AlertCode.PANIC_ACKNOWLEDGED)
    try:
        result = sender.send(route, encode_downlink([command]))
    except DownlinkError as exc:
        log.warning("panic acknowledged, wearer not told", extra={"alert_id": alert_id, "reason": str(exc)})
        return AcknowledgedAlert(**out.model_dump(), wearer_notified=False, wearer_error=str(exc))
    # Audited like every downlink: what reached whose badge, by which key.
    record_access(request.app.state.session_factory, principal, action="downlink", facility_id=out.facility_id,
                  badge=result.dev_eui, detail={"network": result.network, "payload_hex": result.payload_hex,
                                                "commands": [command_to_json(command)], "alert_id": alert_id})
    return AcknowledgedAlert(**out.model_dump(), wearer_notified=True)
