"""``POST /api/v1/badges/{dev_eui}/downlink``: an admin sends fPort-2 commands to one badge.

Commands are those of the protocol (``vectors.json`` ``downlinks``): ``gnss_interval``,
``fix_now``, ``uplink_interval``, ``alert``. The route encodes them with the shared codec and
hands the bytes to :class:`app.notify.downlinks.DownlinkSender`. 202: the network server accepted the
downlink into its queue; the badge receives it after its next uplink (class A).
"""

from __future__ import annotations

import logging
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Request
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.access.audit import record_access
from app.access.auth import Principal, facility_scope, require_role
from app.api.deps import AUTH_ERRORS, ErrorResponse, downlink_sender, get_session
from app.db.models import Badge
from app.notify.downlinks import DownlinkDeliveryError, DownlinkRoute, DownlinkSender, NoDownlinkRoute
from ingest.codec import AlertCode, EncodeError, command_from_json, encode_downlink
from ingest.messages import is_dev_eui

log = logging.getLogger(__name__)

router = APIRouter(tags=["badges"])

class GnssIntervalCommand(BaseModel):
    cmd: Literal["gnss_interval"]
    seconds: int = Field(ge=0, le=0xFFFF, description="GNSS fix interval; 0 = GNSS off except on request")


class FixNowCommand(BaseModel):
    cmd: Literal["fix_now"]


class UplinkIntervalCommand(BaseModel):
    cmd: Literal["uplink_interval"]
    seconds: int = Field(ge=0, le=0xFFFF)


class AlertCommand(BaseModel):
    cmd: Literal["alert"]
    code: int = Field(
        ge=int(min(AlertCode)), le=int(max(AlertCode)),
        description=", ".join(f"{code.value} {code.name.lower().replace('_', ' ')}" for code in AlertCode),
    )


DownlinkCommand = Annotated[
    GnssIntervalCommand | FixNowCommand | UplinkIntervalCommand | AlertCommand, Field(discriminator="cmd")
]


class DownlinkRequest(BaseModel):
    commands: list[DownlinkCommand] = Field(
        min_length=1,
        max_length=16,
        examples=[[{"cmd": "fix_now"}, {"cmd": "alert", "code": 1}]],
    )


class DownlinkResponse(BaseModel):
    status: Literal["queued"] = "queued"
    dev_eui: str
    network: str
    f_port: int
    payload_hex: str = Field(examples=["020401"])


@router.post(
    "/badges/{dev_eui}/downlink",
    status_code=202,
    response_model=DownlinkResponse,
    summary="Send downlink commands to a badge",
    responses={
        **AUTH_ERRORS,
        404: {"model": ErrorResponse, "description": "No such badge (or of another facility)"},
        409: {"model": ErrorResponse, "description": "The badge cannot be reached (no downlink route yet)"},
        422: {"description": "Invalid commands"},
        502: {"model": ErrorResponse, "description": "The network server refused or was unreachable"},
    },
)
def send_downlink(
    request: Request,
    body: DownlinkRequest,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
    sender: Annotated[DownlinkSender, Depends(downlink_sender)],
    dev_eui: Annotated[str, Path(description="16 hex digits, case-insensitive")],
) -> DownlinkResponse:
    if not is_dev_eui(dev_eui):
        raise HTTPException(404, "badge not found")
    badge = session.scalar(select(Badge).where(Badge.dev_eui == dev_eui.lower()))
    scope = facility_scope(principal)
    if badge is None or (scope is not None and badge.facility_id != scope):
        raise HTTPException(404, "badge not found")
    try:
        payload = encode_downlink([command_from_json(command.model_dump()) for command in body.commands])
    except EncodeError as exc:
        raise HTTPException(422, str(exc)) from None
    route = DownlinkRoute.from_badge(badge)
    facility_id = badge.facility_id
    session.close()  # do not hold a pooled connection while waiting on the network server
    try:
        result = sender.send(route, payload)
    except NoDownlinkRoute as exc:
        raise HTTPException(409, str(exc)) from None
    except DownlinkDeliveryError as exc:
        log.warning("downlink failed", extra={"dev_eui": route.dev_eui, "reason": str(exc)})
        raise HTTPException(502, str(exc)) from None
    # What was sent to whose badge, and by which key (an alert reaches a person).
    record_access(
        request.app.state.session_factory,
        principal,
        action="downlink",
        facility_id=facility_id,
        badge=result.dev_eui,
        detail={
            "network": result.network,
            "payload_hex": result.payload_hex,
            "commands": [command.model_dump() for command in body.commands],
        },
    )
    return DownlinkResponse(
        dev_eui=result.dev_eui, network=result.network, f_port=result.f_port, payload_hex=result.payload_hex
    )
