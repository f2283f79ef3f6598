"""``/keys``: API keys. Admins manage the admin/manager/ingest keys of their facility (an ingest
key an admin makes delivers to that facility only); operators manage every key, operator keys and
deployment ingest keys (no facility: they deliver to any facility by the application mapping)
included. The secret is shown once, in the creation answer; listings show the ``bt_<prefix>`` of
generated keys and nothing of bootstrap secrets."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Request, status
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from app.access.auth import Principal, facility_scope, require_role
from app.access.keys import InvalidKeyRequest, create_key, list_keys, revoke_key, shown_prefix
from app.api.deps import (
    AUTH_ERRORS,
    MAX_ID,
    FacilityFilter,
    Text,
    error_responses,
    get_session,
)
from app.db.models import ApiKey, Facility

router = APIRouter(tags=["keys"], responses=AUTH_ERRORS)

KeyId = Annotated[int, Path(ge=1, le=MAX_ID, description="key id")]


class KeyOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 7, "name": "dashboard", "role": "manager", "facility_id": 1, "prefix": "bt_3f9a0c1d",
        "created_at": "2026-12-01T08:00:00Z", "last_used_at": "2026-12-12T05:00:00Z", "revoked_at": None,
    }]})

    id: int = Field(examples=[7])
    name: str = Field(examples=["dashboard"])
    role: str = Field(examples=["manager"])
    facility_id: int | None = Field(
        description="null for operator keys and deployment ingest keys (every facility, by application mapping)",
        examples=[1])
    prefix: str | None = Field(description="`bt_<prefix>` of a generated key, to tell keys apart; null for "
                                           "bootstrap keys (their secret has no public part)",
                               examples=["bt_3f9a0c1d"])
    created_at: datetime
    last_used_at: datetime | None = None
    revoked_at: datetime | None = None


class KeyCreated(KeyOut):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 8, "name": "dashboard", "role": "manager", "facility_id": 1, "prefix": "bt_3f9a0c1d",
        "created_at": "2026-12-12T05:10:00Z", "last_used_at": None, "revoked_at": None,
        "token": "bt_3f9a0c1d_q3J8w0c2y5Zr1hK7uLmN4pXvB6tE9sAaD0fG2iHjKlM",
    }]})

    token: str = Field(description="the secret: shown this once, stored only as a hash",
                       examples=["bt_3f9a0c1d_7Qm2...."])


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: Text = Field(min_length=1, max_length=200, pattern=r"\S", examples=["dashboard"])
    role: Literal["operator", "admin", "manager", "ingest"] = Field(examples=["manager"])
    facility_id: int | None = Field(
        default=None, ge=1, le=MAX_ID,
        description="operators: the key's facility; absent for an operator key or a deployment ingest key "
                    "(admins: their own, may be omitted)",
    )


def key_out(key: ApiKey) -> KeyOut:
    return KeyOut(
        id=key.id, name=key.name, role=key.role, facility_id=key.facility_id, prefix=shown_prefix(key),
        created_at=key.created_at,
        last_used_at=key.last_used_at, revoked_at=key.revoked_at,
    )


def _visible_key(session: Session, principal: Principal, key_id: int) -> ApiKey:
    key = session.get(ApiKey, key_id)
    if key is None or (not principal.is_operator and key.facility_id != principal.facility_id):
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="key not found")
    return key


@router.get("/keys", response_model=list[KeyOut], responses=error_responses(404, 422), summary="List API keys")
def get_keys(
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
    facility: FacilityFilter = None,
) -> list[KeyOut]:
    scope = facility_scope(principal, facility)
    keys = list_keys(session, scope, all_facilities=scope is None)
    return [key_out(key) for key in keys]


@router.post(
    "/keys",
    response_model=KeyCreated,
    status_code=status.HTTP_201_CREATED,
    responses=error_responses(400, 404, 422),
    summary="Create an API key (the secret is in this answer only)",
)
def post_key(
    body: KeyCreate,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> KeyCreated:
    if principal.is_operator:
        facility_id = None if body.role == "operator" else body.facility_id
        if body.role not in ("operator", "ingest") and facility_id is None:
            raise HTTPException(status_code=status.HTTP_400_BAD_REQUEST, detail=f"a {body.role} key needs facility_id")
        if body.role == "operator" and body.facility_id is not None:
            raise HTTPException(status_code=status.HTTP_400_BAD_REQUEST, detail="operator keys belong to no facility")
    else:
        if body.role == "operator":
            raise HTTPException(status_code=status.HTTP_403_FORBIDDEN, detail="admins may not create operator keys")
        facility_id = facility_scope(principal, body.facility_id)  # another facility -> 404
    if facility_id is not None and session.get(Facility, facility_id) is None:
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="facility not found")
    try:
        created = create_key(session, role=body.role, facility_id=facility_id, name=body.name.strip())
    except InvalidKeyRequest as error:
        session.rollback()
        raise HTTPException(status_code=status.HTTP_400_BAD_REQUEST, detail=str(error)) from None
    session.commit()
    return KeyCreated(**key_out(created.key).model_dump(), token=created.token)


@router.delete(
    "/keys/{key_id}", response_model=KeyOut, responses=error_responses(404, 422), summary="Revoke an API key"
)
def delete_key(
    request: Request,
    key_id: KeyId,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> KeyOut:
    key = revoke_key(_visible_key(session, principal, key_id))
    session.commit()
    request.app.state.key_cache.forget(key.secret_hash)  # other processes: within their TTL
    return key_out(key)
