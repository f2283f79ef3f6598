"""``POST /api/v1/facilities/{id}/evacuate``: tell every wearer of a facility to evacuate.

An emergency (a fire, a gas release) needs every worn badge alerted at once, not one badge
downlink per request: this sends protocol command 0x04 code 3 ("evacuate") to each active badge
of the facility (or to the badges named), in parallel through each badge's downlink route, and
answers once every network server has taken or refused its downlink, so the person who pressed
the button learns at once which wearers could not be reached (no downlink route yet, a refused
push) and must be found another way. One audit entry records who evacuated whom. A call for
the whole facility also starts its evacuation (or joins the one running): the muster board of
app/api/routers/evacuations.py.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.access.audit import record_access
from app.access.auth import Principal, require_role
from app.api.deps import AUTH_ERRORS, downlink_sender, error_responses, get_session
from app.api.routers.facilities import FacilityId, visible_facility
from app.db.engine import writer_engine
from app.db.models import Badge
from app.evacuations import store as evacuations
from app.notify.downlinks import DownlinkError, DownlinkRoute, DownlinkSender
from ingest.codec import Alert, AlertCode, encode_downlink
from ingest.messages import DEV_EUI_PATTERN

log = logging.getLogger(__name__)

router = APIRouter(tags=["facilities"], responses=AUTH_ERRORS)

# Downlinks in flight at once: network servers answer a push in milliseconds to seconds, and a
# facility has up to 10,000 badges.
PARALLEL_SENDS = 16


class EvacuateRequest(BaseModel):
    badges: list[Annotated[str, Field(pattern=DEV_EUI_PATTERN)]] | None = Field(
        default=None, max_length=10_000,
        description="DevEUIs of the facility's badges to alert; null or absent: every active badge")


class Unreached(BaseModel):
    badge: str = Field(examples=["70b3d57ed0001a2b"])
    reason: str = Field(examples=["badge 70b3d57ed0001a2b: no X-Downlink-Push URL received yet"])


class EvacuateResult(BaseModel):
    facility_id: int
    queued: int = Field(description="badges whose network server took the evacuate downlink into its queue")
    unreached: list[Unreached] = Field(description="badges that could not be told: find these wearers another way")
    unknown: list[str] = Field(default=[], description="requested DevEUIs that are not badges of this facility")
    evacuation_id: int | None = Field(default=None, description=(
        "the facility's evacuation (GET /evacuations/{id}: its muster board), started by this call or already "
        "running; null when only named badges were alerted"))


def _send(sender: DownlinkSender, route: DownlinkRoute, payload: bytes) -> str | None:
    """None once queued, else why not."""
    try:
        sender.send(route, payload)
        return None
    except DownlinkError as exc:  # NoDownlinkRoute, delivery refused or unreachable
        return str(exc)
    except Exception as exc:  # noqa: BLE001 - one badge's failure must not hide the others'
        log.exception("evacuate downlink failed unexpectedly", extra={"dev_eui": route.dev_eui})
        return f"unexpected error: {type(exc).__name__}"


@router.post(
    "/facilities/{facility_id}/evacuate",
    response_model=EvacuateResult,
    responses=error_responses(404, 422),
    summary="Alert every wearer of a facility to evacuate (command 0x04 code 3)",
)
def evacuate(
    request: Request,
    facility_id: FacilityId,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
    sender: Annotated[DownlinkSender, Depends(downlink_sender)],
    body: EvacuateRequest | None = None,
) -> EvacuateResult:
    visible_facility(session, principal, facility_id)  # 404: unknown, or another facility's key
    pressed_at = datetime.now(UTC)  # the evacuation starts when it is asked for, not once every wearer is told
    query = select(Badge).where(Badge.facility_id == facility_id)
    named = None if body is None or body.badges is None else {dev.lower() for dev in body.badges}
    query = query.where(Badge.active.is_(True)) if named is None else query.where(Badge.dev_eui.in_(named))
    routes = [DownlinkRoute.from_badge(badge) for badge in session.scalars(query.order_by(Badge.dev_eui))]
    session.close()  # do not hold a pooled connection while the network servers answer
    unknown = sorted(named - {route.dev_eui for route in routes}) if named is not None else []

    payload = encode_downlink([Alert(AlertCode.EVACUATE)])
    with ThreadPoolExecutor(max_workers=PARALLEL_SENDS, thread_name_prefix="evacuate") as pool:
        reasons = list(pool.map(lambda route: _send(sender, route, payload), routes))
    unreached = [Unreached(badge=route.dev_eui, reason=reason)
                 for route, reason in zip(routes, reasons, strict=True) if reason is not None]
    queued = len(routes) - len(unreached)
    log.warning("evacuation sent", extra={"facility_id": facility_id, "queued": queued,
                                          "unreached": len(unreached), "key_id": principal.key_id})
    record_access(request.app.state.session_factory, principal, action="downlink", facility_id=facility_id,
                  detail={"evacuate": True, "payload_hex": payload.hex(), "queued": queued,
                          "unreached": [item.badge for item in unreached], "unknown": unknown})
    evacuation_id = None
    if named is None:  # the whole facility: its muster board
        with request.app.state.session_factory(bind=writer_engine(request.app.state.engine)) as tx:
            evacuation_id = evacuations.begin(tx, facility_id, key_id=principal.key_id, queued=queued,
                                              unreached=[item.badge for item in unreached], now=pressed_at).id
            tx.commit()
    return EvacuateResult(facility_id=facility_id, queued=queued, unreached=unreached, unknown=unknown,
                          evacuation_id=evacuation_id)
