"""``/subscriptions``: outgoing alert webhooks of a facility (admin; operators name the facility).

The secret is write-only: it is never returned, not even in the creation answer (the admin chose
it and has it). Validation answers 422 with reasons: ``url`` http(s), at most 2048 characters,
not a non-public address (the SSRF guard); ``secret`` 16-256
characters; ``types`` a non-empty list of known alert types, or null/omitted for every type
(future types included). Unknown types are refused rather than stored: a misspelt type would
silently never match, and for safety alerts that is worse than a 422. A new subscription starts
after the newest existing alert (no history flood).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.access.auth import Principal, facility_scope, require_role
from app.alerts.body import ALERT_TYPES
from app.api.deps import AUTH_ERRORS, MAX_ID, FacilityFilter, Text, error_responses, get_session
from app.api.routers.facilities import visible_facility
from app.db.models import Subscription
from app.notify.webhooks.store import current_max_alert_id
from app.notify.webhooks.urlpolicy import MAX_URL_LENGTH, UrlPolicy, parse_networks

router = APIRouter(tags=["subscriptions"], responses=AUTH_ERRORS)

SubscriptionId = Annotated[int, Path(ge=1, le=MAX_ID, description="subscription id")]
# The engine's list: a type it learns to raise is accepted here at once.
AlertType = Literal[ALERT_TYPES]  # type: ignore[valid-type]

Url = Annotated[Text, Field(min_length=1, max_length=MAX_URL_LENGTH, examples=["https://hooks.example.com/badgetrack"])]
Secret = Annotated[Text, Field(min_length=16, max_length=256, description="HMAC-SHA256 key; write-only")]
Types = Annotated[
    list[AlertType] | None,
    Field(min_length=1, max_length=32, description="alert types to deliver; null = every type",
          examples=[["panic", "geofence_enter"]]),
]


class SubscriptionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    url: Url
    secret: Secret
    types: Types = None
    active: bool = True
    facility_id: int | None = Field(
        default=None, ge=1, le=MAX_ID, description="operators: the facility (admins: their own, may be omitted)"
    )


class SubscriptionUpdate(BaseModel):
    """Fields to change; omitted ones stay. ``types: null`` means every type."""

    model_config = ConfigDict(extra="forbid")

    url: Url | None = None
    secret: Secret | None = None
    types: Types = None
    active: bool | None = None


class SubscriptionOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 3, "facility_id": 1, "url": "https://hooks.example.com/badgetrack", "types": ["panic"],
        "active": True, "created_at": "2026-12-12T08:00:00Z", "updated_at": None, "cursor": 120,
        "failures": 0, "next_attempt_at": None, "last_error": None, "last_success_at": "2026-12-12T08:05:00Z",
    }]})

    id: int
    facility_id: int
    url: str
    types: list[str] | None = Field(description="null: every type")
    active: bool
    created_at: datetime
    updated_at: datetime | None = None
    cursor: int = Field(description="id of the last alert delivered or skipped")
    failures: int = Field(description="consecutive failed attempts")
    next_attempt_at: datetime | None = Field(default=None, description="retry time after a failure")
    last_error: str | None = None
    last_success_at: datetime | None = None


def subscription_out(row: Subscription) -> SubscriptionOut:
    return SubscriptionOut(
        id=row.id, facility_id=row.facility_id, url=row.url, types=row.types, active=row.active,
        created_at=row.created_at, updated_at=row.updated_at, cursor=row.cursor,
        failures=row.failures, next_attempt_at=row.next_attempt_at, last_error=row.last_error,
        last_success_at=row.last_success_at,
    )


def _invalid(field: str, message: str) -> HTTPException:
    """A 422 shaped like FastAPI's own validation errors."""
    return HTTPException(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        detail=[{"loc": ["body", field], "msg": message, "type": "value_error"}],
    )


def _checked_url(request: Request, url: str) -> str:
    policy = UrlPolicy(parse_networks(request.app.state.settings.webhook_allow_networks))
    try:
        return policy.check_url(url)
    except ValueError as error:
        raise _invalid("url", str(error)) from None


def _unique(types: list[AlertType] | None) -> list[str] | None:
    return None if types is None else list(dict.fromkeys(types))


def _visible(session: Session, principal: Principal, subscription_id: int) -> Subscription:
    row = session.get(Subscription, subscription_id)
    if row is None or (not principal.is_operator and row.facility_id != principal.facility_id):
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="subscription not found")
    return row


def _wake(request: Request) -> None:
    request.app.state.webhook_worker.wake()


@router.post(
    "/subscriptions", response_model=SubscriptionOut, status_code=status.HTTP_201_CREATED,
    responses=error_responses(404, 422), summary="Create an outgoing alert webhook",
)
def create_subscription(
    request: Request,
    body: SubscriptionCreate,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> SubscriptionOut:
    if principal.is_operator:
        if body.facility_id is None:
            raise _invalid("facility_id", "operators must name the subscription's facility_id")
        facility_id: int | None = body.facility_id
    else:
        facility_id = facility_scope(principal, body.facility_id)  # another facility -> 404
    assert facility_id is not None
    visible_facility(session, principal, facility_id)  # 404: unknown, or another facility's key
    url = _checked_url(request, body.url)
    row = Subscription(
        facility_id=facility_id, url=url, secret=body.secret, types=_unique(body.types), active=body.active,
        cursor=current_max_alert_id(session), failures=0, created_at=datetime.now(UTC),
    )
    session.add(row)
    session.commit()
    return subscription_out(row)


@router.get(
    "/subscriptions", response_model=list[SubscriptionOut], responses=error_responses(404, 422),
    summary="List alert webhooks",
)
def list_subscriptions(
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
    facility: FacilityFilter = None,
) -> list[SubscriptionOut]:
    scope = facility_scope(principal, facility)
    query = select(Subscription).order_by(Subscription.id)
    if scope is not None:
        query = query.where(Subscription.facility_id == scope)
    return [subscription_out(row) for row in session.scalars(query)]


@router.get(
    "/subscriptions/{subscription_id}", response_model=SubscriptionOut, responses=error_responses(404, 422),
    summary="One alert webhook with its delivery state",
)
def get_subscription(
    subscription_id: SubscriptionId,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> SubscriptionOut:
    return subscription_out(_visible(session, principal, subscription_id))


@router.put(
    "/subscriptions/{subscription_id}", response_model=SubscriptionOut, responses=error_responses(404, 422),
    summary="Change url, secret, types or active (omitted fields stay)",
    description=(
        "Changing url, secret or active clears the failure backoff, so the next delivery is tried at "
        "once. Re-activating resumes at the cursor: alerts raised while inactive are delivered."
    ),
)
def update_subscription(
    request: Request,
    subscription_id: SubscriptionId,
    body: SubscriptionUpdate,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> SubscriptionOut:
    row = _visible(session, principal, subscription_id)
    given = body.model_fields_set
    for field in ("url", "secret", "active"):
        if field in given and getattr(body, field) is None:
            raise _invalid(field, f"{field} must not be null")
    if body.url is not None:
        row.url = _checked_url(request, body.url)
    if body.secret is not None:
        row.secret = body.secret
    if "types" in given:
        row.types = _unique(body.types)
    if body.active is not None:
        row.active = body.active
    if given & {"url", "secret", "active"}:
        row.failures, row.next_attempt_at, row.last_error = 0, None, None
    row.updated_at = datetime.now(UTC)
    session.commit()
    _wake(request)
    return subscription_out(row)


@router.delete(
    "/subscriptions/{subscription_id}", status_code=status.HTTP_204_NO_CONTENT,
    responses=error_responses(404, 422), summary="Delete an alert webhook",
)
def delete_subscription(
    subscription_id: SubscriptionId,
    principal: Annotated[Principal, Depends(require_role("admin"))],
    session: Annotated[Session, Depends(get_session)],
) -> Response:
    session.delete(_visible(session, principal, subscription_id))
    session.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
