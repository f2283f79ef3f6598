"""Bearer-token authentication and role checks for every HTTP route.

``require_role("manager", "admin")`` is a FastAPI dependency returning the caller's
:class:`Principal`. Operators pass every role check (they are the deployment's staff and act
across facilities); listing ``"operator"`` explicitly is allowed but not needed. To forbid
operators (the ingest routes do: an operator has no business posting uplinks as a network
server), pass ``operator=False``.

Status codes (CONTRACT.md): no token, an unknown or revoked token -> 401 with
``WWW-Authenticate: Bearer``; a valid token whose role may not act -> 403. Facility scoping is
not done here but by the routes (:func:`facility_scope`), which answer 404 for another
facility's objects so that their existence does not leak.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, WebSocket, WebSocketException, status
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.access.key_cache import KeyCache
from app.access.keys import ROLES, find_active_key, hash_token
from app.db.models import ApiKey

log = logging.getLogger(__name__)

# Writing last_used_at on every request would turn every read into a write; a minute is enough
# to tell live keys from dead ones.
_LAST_USED_RESOLUTION = timedelta(minutes=1)

bearer_scheme = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    description="An API key: `Authorization: Bearer bt_<prefix>_<secret>` (or a bootstrap token).",
)


@dataclass(frozen=True, slots=True)
class Principal:
    """Who is calling: the key, its role, and its facility (None for operators and deployment
    ingest keys)."""

    key_id: int
    role: str
    facility_id: int | None

    @property
    def is_operator(self) -> bool:
        return self.role == "operator"


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED, detail=detail, headers={"WWW-Authenticate": "Bearer"}
    )


def token_from_request(credentials: HTTPAuthorizationCredentials | None) -> str | None:
    """The bearer token of an HTTP request (WebSockets: :func:`authenticate_websocket`)."""
    if credentials is not None and credentials.credentials:
        return credentials.credentials
    return None


def cached_principal(cache: KeyCache[Principal] | None, token: str | None) -> Principal | None:
    """The Principal of ``token`` if ``cache`` holds it (no database, no thread hop), else None."""
    return cache.get(hash_token(token)) if cache is not None and token else None


def authenticate(
    session_factory: sessionmaker[Session], token: str | None, cache: KeyCache[Principal] | None = None
) -> Principal:
    """Resolve ``token`` to a Principal or raise 401. Usable outside FastAPI (WebSocket handlers).
    With ``cache``, a key resolved within its TTL is not looked up again (app/access/key_cache.py)."""
    if not token:
        raise _unauthorized("missing bearer token")
    principal = cached_principal(cache, token)
    if principal is not None:
        return principal
    with session_factory() as session:
        key = find_active_key(session, token)
        if key is None:
            raise _unauthorized("invalid or revoked API key")
        principal = Principal(key_id=key.id, role=key.role, facility_id=key.facility_id)
        last_used = key.last_used_at
        session.rollback()  # end the read transaction before writing (SQLite WAL snapshot rules)
        now = datetime.now(UTC)
        if last_used is None or now - last_used > _LAST_USED_RESOLUTION:
            try:
                session.execute(update(ApiKey).where(ApiKey.id == key.id).values(last_used_at=now))
                session.commit()
            except SQLAlchemyError:  # best effort: a busy database must not fail the request
                session.rollback()
                log.debug("last_used_at not updated", extra={"key_id": principal.key_id}, exc_info=True)
    if cache is not None:
        cache.put(hash_token(token), principal)
    return principal


_EARLY_PRINCIPAL = "early_principal"


def remember_principal(state: dict[str, Any], token: str | None, principal: Principal) -> None:
    """Keep a request's principal, authenticated before its body was read (app/api/body_guard.py),
    in the request state for :func:`require_role`, so that the key is looked up once."""
    state[_EARLY_PRINCIPAL] = (token, principal)


def _remembered(request: Request, token: str | None) -> Principal | None:
    early = getattr(request.state, _EARLY_PRINCIPAL, None)
    return early[1] if early is not None and early[0] == token else None


def require_role(*roles: str, operator: bool = True) -> Callable[..., Awaitable[Principal]]:
    """A dependency admitting keys whose role is in ``roles`` (plus operators unless ``operator=False``)."""
    unknown = set(roles) - set(ROLES)
    if unknown:
        raise ValueError(f"unknown roles {sorted(unknown)}")
    allowed = frozenset(roles) | ({"operator"} if operator else frozenset())

    async def dependency(
        request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
    ) -> Principal:
        token = token_from_request(credentials)
        cache = request.app.state.key_cache
        principal = _remembered(request, token) or cached_principal(cache, token)
        if principal is None:  # the database lookup blocks: in the threadpool
            principal = await run_in_threadpool(authenticate, request.app.state.session_factory, token, cache)
        if principal.role not in allowed:
            raise HTTPException(
                status_code=status.HTTP_403_FORBIDDEN,
                detail=f"role {principal.role!r} may not do this (needs {' or '.join(sorted(allowed))})",
            )
        request.state.principal = principal
        return principal

    dependency.__name__ = f"require_role_{'_'.join(sorted(allowed))}"
    # Read when the OpenAPI document is built, to publish each operation's roles (x-roles).
    dependency.allowed_roles = tuple(sorted(allowed))  # type: ignore[attr-defined]
    return dependency


def websocket_token(websocket: WebSocket) -> str:
    """The token of a WebSocket handshake: ``Authorization: Bearer``, else ``?token=``; "" if none."""
    header = websocket.headers.get("authorization", "")
    scheme, _, credentials = header.partition(" ")
    token = credentials.strip() if scheme.lower() == "bearer" else ""
    return token or websocket.query_params.get("token", "")


def authenticate_websocket(
    websocket: WebSocket, *roles: str, operator: bool = True, token: str | None = None
) -> Principal:
    """The Principal of a WebSocket (``token``, else the handshake's: :func:`websocket_token`).

    FastAPI's HTTP security dependencies do not run on WebSocket routes, so a ``/live`` handler
    calls this first. Failures raise ``WebSocketException`` with close code 1008 (policy
    violation): before the handshake is accepted, clients see a rejected upgrade; after it (a
    token sent in a first message), a close frame.
    """
    token = websocket_token(websocket) if token is None else token
    allowed = frozenset(roles) | ({"operator"} if operator else frozenset())
    try:
        principal = authenticate(websocket.app.state.session_factory, token or None, websocket.app.state.key_cache)
    except HTTPException as error:
        raise WebSocketException(code=status.WS_1008_POLICY_VIOLATION, reason=str(error.detail)) from None
    if principal.role not in allowed:
        raise WebSocketException(
            code=status.WS_1008_POLICY_VIOLATION, reason=f"role {principal.role!r} may not do this"
        )
    return principal


def facility_scope(principal: Principal, requested_facility_id: int | None = None) -> int | None:
    """The facility a query must be filtered by; None means every facility (operators only).

    A facility-bound key asking for another facility gets 404 (no leak); an operator's optional
    ``?facility=`` filter narrows to that facility.
    """
    if principal.is_operator:
        return requested_facility_id
    if principal.facility_id is None:  # a deployment ingest key: it reads nothing
        raise HTTPException(status_code=status.HTTP_403_FORBIDDEN, detail="this key reads no facility")
    if requested_facility_id is not None and requested_facility_id != principal.facility_id:
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail="facility not found")
    return principal.facility_id
