"""``GET /api/v1/me``: who the caller's key is (role, facility), so that a client shows only what
the key may do (the control room's zone editor for admins, read-only zones for managers)
instead of learning it from refusals."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from app.access.auth import Principal, require_role
from app.api.deps import AUTH_ERRORS

router = APIRouter(tags=["keys"], responses=AUTH_ERRORS)


class Me(BaseModel):
    key_id: int
    role: str = Field(examples=["manager"])
    facility_id: int | None = Field(description="null for operators (every facility)")


@router.get("/me", response_model=Me, summary="The calling key's role and facility")
def get_me(principal: Annotated[Principal, Depends(require_role("manager", "admin", "ingest"))]) -> Me:
    return Me(key_id=principal.key_id, role=principal.role, facility_id=principal.facility_id)
