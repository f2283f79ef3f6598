"""``/evacuations``: the muster board of an evacuation (started by ``POST
/facilities/{id}/evacuate``), its end, and its record as CSV.

The board says, per active badge of the facility, ``safe`` (its 95 % circle inside a muster
zone), ``in_danger`` or ``unknown`` (app/evacuations/muster.py), with its last position, radius
and age; it is streamed as ``muster`` live messages while the evacuation runs
(app/evacuations/watch.py). Every read of a board or of its record is audited (action
``evacuation``): it holds every wearer's position.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, status
from fastapi.responses import Response
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.access.audit import record_access
from app.access.auth import Principal, facility_scope, require_role
from app.api.deps import AUTH_ERRORS, MAX_ID, FacilityFilter, error_responses, get_session
from app.db.models import Evacuation
from app.evacuations import store
from app.notify.live import MUSTER, LiveMessage

router = APIRouter(tags=["evacuations"], responses=AUTH_ERRORS)

READERS = ("manager", "admin")
EvacuationId = Annotated[int, Path(ge=1, le=MAX_ID, description="evacuation id")]


class MusterCounts(BaseModel):
    in_danger: int
    unknown: int
    safe: int


class MusterBadge(BaseModel):
    badge: str = Field(examples=["70b3d57ed0001a2b"])
    name: str
    status: str = Field(description="safe | in_danger | unknown", examples=["in_danger"])
    time: str | None = Field(description="badge time of its newest fused position")
    lat: float | None
    lon: float | None
    accuracy_m: float | None = Field(description="radius of its 95 % circle")
    age_s: float | None = Field(description="seconds since its newest uplink (an ended board: since its position)")


class MusterBoard(BaseModel):
    id: int
    facility_id: int
    started_at: str
    ended_at: str | None
    elapsed_s: float = Field(description="seconds since the start (an ended board: its duration)")
    queued: int = Field(description="badges whose network server took the evacuate downlink")
    unreached: list[str] = Field(description="badges that could not be told")
    counts: MusterCounts
    badges: list[MusterBadge] = Field(description="the unaccounted first: in danger, unknown, then safe")
    updated_at: str


class EvacuationSummary(BaseModel):
    id: int
    facility_id: int
    started_at: datetime
    ended_at: datetime | None
    queued: int


def _visible(session: Session, principal: Principal, evacuation_id: int) -> Evacuation:
    evacuation = session.get(Evacuation, evacuation_id)
    scope = facility_scope(principal)
    if evacuation is None or (scope is not None and evacuation.facility_id != scope):
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="evacuation not found")
    return evacuation


def _audit(request: Request, principal: Principal, evacuation: Evacuation, what: str) -> None:
    record_access(request.app.state.session_factory, principal, action="evacuation",
                  facility_id=evacuation.facility_id, range_start=evacuation.started_at,
                  range_end=evacuation.ended_at, detail={"evacuation": evacuation.id, what: True})


@router.get("/evacuations", response_model=list[EvacuationSummary], responses=error_responses(404, 422),
            summary="Evacuations, newest first")
def list_evacuations(
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
    facility: FacilityFilter = None,
    active: Annotated[bool, Query(description="only the running ones")] = False,
) -> list[EvacuationSummary]:
    scope = facility_scope(principal, facility)
    if active:
        rows = store.active(session, scope)
    else:
        query = select(Evacuation).order_by(Evacuation.id.desc()).limit(1000)
        rows = list(session.scalars(query if scope is None else query.where(Evacuation.facility_id == scope)))
    return [EvacuationSummary(id=e.id, facility_id=e.facility_id, started_at=e.started_at, ended_at=e.ended_at,
                              queued=e.queued) for e in rows]


@router.get("/evacuations/{evacuation_id}", response_model=MusterBoard, responses=error_responses(404, 422),
            summary="The muster board: who is safe, in danger, unknown")
def get_evacuation(
    request: Request,
    evacuation_id: EvacuationId,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
) -> MusterBoard:
    evacuation = _visible(session, principal, evacuation_id)
    body = MusterBoard.model_validate(store.board_of(session, evacuation, datetime.now(UTC)).as_json())
    session.close()
    _audit(request, principal, evacuation, "board")
    return body


@router.post("/evacuations/{evacuation_id}/end", response_model=MusterBoard,
             responses=error_responses(404, 409, 422), summary="End an evacuation; its board is kept as the record")
def end_evacuation(
    request: Request,
    evacuation_id: EvacuationId,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> MusterBoard:
    evacuation = _visible(session, principal, evacuation_id)
    if evacuation.ended_at is not None:
        raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail="evacuation already ended")
    body = store.end(session, evacuation, key_id=principal.key_id, now=datetime.now(UTC)).as_json()
    session.commit()
    request.app.state.live.publish(LiveMessage.make(MUSTER, evacuation.facility_id, None, body))
    _audit(request, principal, evacuation, "end")
    return MusterBoard.model_validate(body)


@router.get("/evacuations/{evacuation_id}/csv", response_class=Response, responses={
    200: {"content": {"text/csv": {}}, "description": "every status change of every badge"},
    **error_responses(404, 422)}, summary="The record of an evacuation as CSV")
def evacuation_csv(
    request: Request,
    evacuation_id: EvacuationId,
    principal: Annotated[Principal, Depends(require_role(*READERS))],
    session: Annotated[Session, Depends(get_session)],
) -> Response:
    evacuation = _visible(session, principal, evacuation_id)
    text = store.record_csv(session, evacuation, datetime.now(UTC))
    session.close()
    _audit(request, principal, evacuation, "csv")
    return Response(text, media_type="text/csv", headers={
        "Content-Disposition": f'attachment; filename="evacuation-{evacuation.id}.csv"'})
