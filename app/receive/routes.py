"""Network-server webhooks: The Things Stack v3 and ChirpStack v4 HTTP integrations.

The contract with a network server is "2xx means we have it": a 2xx is answered only after the
pipeline committed the raw message (and its processing result) in one transaction. What the
server can fix by retrying gets a 5xx (database unavailable); what no retry can fix gets a 2xx
(a payload that does not decode is stored as ``decode_error``, or the server would resend it
forever) or a 4xx with a reason (a body that is not a message of that server at all). A device
conflict (the DevEUI is a badge of another facility, ``app.pipeline.ownership``) is a 409 answered
after the raw message was committed as ``conflict``: nothing is lost, nothing is merged.

The pipeline is synchronous and DB-bound: the event loop only reads the body and parses JSON, and
hands the message to the group commit (app/pipeline/group_commit.py), whose thread stores it with
the concurrent requests' messages in one transaction; the request awaits that commit. With group
commit off (``BADGETRACK_GROUP_COMMIT_MAX=1``) the pipeline runs in the threadpool, one message
per transaction.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from pydantic import BaseModel, Field
from sqlalchemy.exc import DataError, OperationalError

from app.access.auth import Principal, require_role
from app.common.strict_json import JsonRefused, loads_strict
from app.notify.push_policy import PushPolicy, RefusedPushUrl
from app.pipeline.group_commit import GroupCommit
from app.pipeline.ingest import ForeignDeviceError
from app.receive.fast_route import IngestRoute
from ingest.chirpstack import parse_chirpstack
from ingest.messages import MessageError, NetworkEvent, NetworkUplink
from ingest.ttn import parse_ttn

log = logging.getLogger(__name__)

# IngestRoute: the declared signature, without FastAPI's per-request dependency solver (every
# uplink is a request here; app/receive/fast_route.py).
router = APIRouter(tags=["ingest"], route_class=IngestRoute)

# ChirpStack's event names are short lower-case words (up, join, status, ack, txack, log,
# location, integration); the stored event column is 32 characters.
_EVENT_RE = re.compile(r"^[A-Za-z0-9_]{1,32}$")

# Operators are refused too: posting uplinks is a network server's job, not staff's.
IngestPrincipal = Annotated[Principal, Depends(require_role("ingest", operator=False))]


class IngestResult(BaseModel):
    """What the network server gets back; it only looks at the status code."""

    status: str = Field(
        description="processed | duplicate | decode_error | ignored | late | simulated | event "
                    "(409 answers: conflict)",
        examples=["processed"]
    )
    uplink_id: int | None = Field(default=None, description="id of the stored raw uplink")
    dev_eui: str | None = Field(default=None, description="16 lower-case hex digits")
    error: str | None = Field(default=None, description="why the payload did not decode (decode_error)")


class IngestError(BaseModel):
    detail: str


_ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": IngestError, "description": "Body is not a JSON object, or a bad query"},
    401: {"description": "Missing or wrong bearer token"},
    403: {"description": "The token's role may not ingest, or its facility does not own the device"},
    409: {"model": IngestError, "description": "The DevEUI is a badge of another facility: the raw message is "
                                               "archived as a conflict (GET /uplinks?status=conflict)"},
    413: {"model": IngestError, "description": "Body larger than BADGETRACK_MAX_INGEST_BODY_BYTES (256 KiB)"},
    422: {"model": IngestError, "description": "JSON, but not a (storable) message of this network server"},
    503: {"model": IngestError, "description": "Database unavailable; the network server retries"},
}

_TTN_EXAMPLE: dict[str, Any] = {
    "end_device_ids": {
        "device_id": "badge-1c0530",
        "application_ids": {"application_id": "site-badges"},
        "dev_eui": "0004A30B001C0530",
    },
    "received_at": "2025-12-12T12:00:11.200000000Z",
    "uplink_message": {
        "f_port": 1,
        "f_cnt": 42,
        "frm_payload": "FWk8A8ACDAA/AtUBXgkAMAKy+wUAKu+MayXjFLjOAAwA+iIVBFcDGA==",
        "rx_metadata": [{"gateway_ids": {"gateway_id": "gw-quay-3"}, "rssi": -97, "snr": 7.25}],
        "received_at": "2025-12-12T12:00:11.200000000Z",
    },
}

_CHIRPSTACK_EXAMPLE: dict[str, Any] = {
    "deduplicationId": "3ac7e3c4-4401-4b8d-9386-000000000000",
    "time": "2025-12-12T12:00:11.187521+00:00",
    "deviceInfo": {
        "applicationId": "17c82e96-be03-4f38-aef3-f83d48582d97",
        "deviceName": "badge 0530",
        "devEui": "0004a30b001c0530",
    },
    "fCnt": 0,
    "fPort": 1,
    "data": "FWk8A8ACDAA/AtUBXgkAMAKy+wUAKu+MayXjFLjOAAwA+iIVBFcDGA==",
    "rxInfo": [{"gatewayId": "0016c001f153a14c", "rssi": -96, "snr": 8.5}],
}


def _json_body_doc(example: dict[str, Any], description: str) -> dict[str, Any]:
    return {
        "requestBody": {
            "required": True,
            "description": description,
            "content": {"application/json": {"schema": {"type": "object"}, "example": example}},
        }
    }


async def _read_json_object(request: Request) -> dict[str, Any]:
    """The body as a JSON object, or the 400 that says why not (its size is capped by
    app/api/body_guard.py, BADGETRACK_MAX_INGEST_BODY_BYTES)."""
    data = await request.body()
    if not data:
        raise HTTPException(400, "empty body: expected a JSON object")
    try:
        body = loads_strict(data)
    except JsonRefused as exc:
        where = "".join(f"[{part!r}]" for part in exc.path)
        raise HTTPException(400, f"body {exc.reason}" + (f" (at {where})" if where else "")) from None
    if not isinstance(body, dict):
        raise HTTPException(400, f"body must be a JSON object, not {type(body).__name__}")
    return body


async def _ingest(request: Request, principal: Principal, message: NetworkUplink | NetworkEvent) -> IngestResult:
    group: GroupCommit = request.app.state.group_commit
    facility_id = principal.facility_id
    try:
        # Batched with concurrent requests; resolved after the commit that holds it.
        outcome = await group.ingest_async(message, key_facility_id=facility_id)
    except ForeignDeviceError as exc:
        log.warning("ingest refused: device of another facility", extra={"dev_eui": message.dev_eui,
                                                                          "key_facility_id": facility_id})
        raise HTTPException(403, str(exc)) from None
    except OperationalError as exc:
        # Connection refused, database restarting, lock timeout: worth a retry by the server.
        log.error("ingest failed: database unavailable", extra={"error": str(exc.orig or exc)})
        raise HTTPException(503, "database unavailable, retry later", headers={"Retry-After": "5"}) from None
    except DataError as exc:
        # A value the adapters let through but the schema cannot hold (an over-long id, say):
        # the message cannot be stored as it is, and a retry would not change that.
        log.warning("ingest refused: value not storable",
                    extra={"dev_eui": message.dev_eui, "error": str(exc.orig or exc)})
        raise HTTPException(422, "message not storable: a field is too long or out of range") from None
    if outcome.status == "conflict":
        archived = f" (archived as uplink {outcome.uplink_id})" if outcome.uplink_id is not None else ""
        raise HTTPException(409, f"{outcome.error}{archived}")
    # Position and alerts to the live stream, alert downlinks to a worker: non-blocking, never raises.
    request.app.state.alert_dispatcher.publish_outcome(outcome)
    result = IngestResult(
        status=outcome.status,
        uplink_id=outcome.uplink_id,
        dev_eui=outcome.dev_eui or message.dev_eui,
        error=outcome.error,
    )
    log.debug(
        "ingested",
        extra={
            "network": message.network,
            "dev_eui": result.dev_eui,
            "status": result.status,
            "uplink_id": result.uplink_id,
        },
    )
    return result


@router.post(
    "/ingest/ttn",
    response_model=IngestResult,
    responses=_ERROR_RESPONSES,
    summary="The Things Stack v3 webhook",
    openapi_extra=_json_body_doc(
        _TTN_EXAMPLE,
        "A webhook message of The Things Stack (uplink_message, join_accept, downlink_*, ...). "
        "X-Downlink-Push and X-Downlink-Apikey headers are kept per device for downlinks.",
    ),
)
async def ingest_ttn(request: Request, principal: IngestPrincipal) -> IngestResult:
    body = await _read_json_object(request)
    try:
        message = parse_ttn(body, request.headers)
    except MessageError as exc:
        log.warning("rejected TTS webhook", extra={"reason": str(exc)})
        raise HTTPException(422, f"not a The Things Stack message: {exc}") from None
    return await _ingest(request, principal, _followable_push(request.app.state.push_policy, message))


def _followable_push(policy: PushPolicy, message: NetworkUplink | NetworkEvent) -> NetworkUplink | NetworkEvent:
    """``message`` without its downlink push target when the push policy would not follow it:
    the uplink is stored and processed all the same, and the badge keeps its previous route."""
    if not isinstance(message, NetworkUplink) or message.downlink is None:
        return message
    try:
        policy.check(message.downlink.push_url)
    except RefusedPushUrl as exc:
        log.warning("downlink push URL refused, not stored", extra={"dev_eui": message.dev_eui, "reason": str(exc)})
        return dataclasses.replace(message, downlink=None)
    return message


@router.post(
    "/ingest/chirpstack",
    response_model=IngestResult,
    responses=_ERROR_RESPONSES,
    summary="ChirpStack v4 HTTP integration (JSON encoding)",
    openapi_extra=_json_body_doc(
        _CHIRPSTACK_EXAMPLE, "A ChirpStack v4 integration event body, JSON encoding (not Protobuf)."
    ),
)
async def ingest_chirpstack(
    request: Request,
    principal: IngestPrincipal,
    event: Annotated[
        str | None,
        Query(description="ChirpStack event type: up, join, status, ack, txack, log, location, integration"),
    ] = None,
) -> IngestResult:
    if event is None or event == "":
        raise HTTPException(400, "missing ?event= (ChirpStack adds it: up, join, status, ack, txack, log)")
    if not _EVENT_RE.match(event):
        raise HTTPException(400, "invalid ?event=: expected a word of at most 32 letters, digits or _")
    body = await _read_json_object(request)
    try:
        message = parse_chirpstack(event, body)
    except MessageError as exc:
        log.warning("rejected ChirpStack event", extra={"event": event, "reason": str(exc)})
        raise HTTPException(422, f"not a ChirpStack {event} event: {exc}") from None
    return await _ingest(request, principal, message)
