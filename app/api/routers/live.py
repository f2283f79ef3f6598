"""``GET /api/v1/live``: the WebSocket stream of positions and alerts of a facility.

Protocol (docs/api.md "Live stream"):

* Auth as every route (``Authorization: Bearer`` or ``?token=``, since browsers cannot set
  headers on a WebSocket); roles operator, admin, manager; a rejected handshake never upgrades.
  A handshake without a token is accepted and its first message must be ``{"auth": "<token>"}``
  within :data:`AUTH_TIMEOUT_S` (answered ``authenticated``; else closed with 1008), so a
  browser need not put the token in a URL that proxies and access logs record.
* The stream is scoped to the key's facility; operators get every facility, or one with
  ``?facility=<id>``. A facility key naming another facility is rejected like an unknown one.
* Server -> client: ``{"type": "position", ...}``, ``{"type": "alert", ...}``, and replies to
  the client's messages: ``subscribed``, ``pong``, ``error`` (bad message; the connection stays).
* Client -> server: ``{"subscribe": {"badges": [...] | null, "types": [...] | null}}`` replaces
  the narrowing (null or absent = all); ``{"ping": <anything>}`` -> ``{"type": "pong", ...}``
  for clients that cannot send protocol pings (browsers). uvicorn's protocol pings keep idle
  connections alive through proxies.
* Opening a stream is recorded in the audit log (action ``live``): it reads positions.
* The key is re-checked every :data:`KEY_RECHECK_S`: a stream of a key revoked meanwhile is
  closed with 1008, so revoking a key ends its access to live positions too.
"""

from __future__ import annotations

import asyncio
import json
import logging
from contextlib import suppress
from dataclasses import dataclass, field
from typing import Any

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect, WebSocketException, status
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.access.audit import record_access
from app.access.auth import Principal, authenticate_websocket, facility_scope, websocket_token
from app.common.strict_json import JsonRefused, loads_strict
from app.db.models import ApiKey
from app.notify.live import MESSAGE_TYPES, LiveFilter, LiveHub, Subscription
from ingest.messages import is_dev_eui

log = logging.getLogger(__name__)

router = APIRouter()

MAX_CLIENT_MESSAGE_CHARS = 64 * 1024
MAX_SUBSCRIBED_BADGES = 10_000
_SUBSCRIBE_KEYS = frozenset({"badges", "types"})
# Sent when the server shuts down or the hub closes a subscription (RFC 6455 7.4.1).
_GOING_AWAY = status.WS_1001_GOING_AWAY
# How often an open stream checks that its key is still active (one primary-key read).
KEY_RECHECK_S = 60.0
# How long a stream opened without a token waits for its {"auth": "<token>"} message.
AUTH_TIMEOUT_S = 10.0


@dataclass(frozen=True, slots=True)
class Subscribe:
    badges: frozenset[str] | None
    types: frozenset[str] | None


@dataclass(frozen=True, slots=True)
class Ping:
    payload: Any


@dataclass(frozen=True, slots=True)
class Auth:
    token: str = field(repr=False)


def parse_client_message(text: str) -> Subscribe | Ping | Auth:
    """A client message, or ValueError saying what is wrong with it (sent back as ``error``)."""
    if len(text) > MAX_CLIENT_MESSAGE_CHARS:
        raise ValueError(f"message longer than {MAX_CLIENT_MESSAGE_CHARS} characters")
    try:
        # Strict (no NaN, no lone surrogates), and a RecursionError (a RuntimeError, which
        # _Connection.run takes for a closed socket) becomes a reason.
        body = loads_strict(text)
    except JsonRefused as exc:
        raise ValueError(f"message {exc.reason}") from None
    if not isinstance(body, dict) or len(body) != 1:
        raise ValueError('expected an object with one key: {"subscribe": {...}} or {"ping": ...}')
    if "ping" in body:
        return Ping(body["ping"])
    if "auth" in body:
        if not isinstance(body["auth"], str) or not body["auth"]:
            raise ValueError('"auth" must be the API key as a string')
        return Auth(body["auth"])
    if "subscribe" not in body:
        raise ValueError(f"unknown message {next(iter(body))!r}: expected 'subscribe' or 'ping'")
    spec = body["subscribe"]
    if not isinstance(spec, dict):
        raise ValueError('"subscribe" must be an object: {"badges": [...], "types": [...]}')
    unknown = set(spec) - _SUBSCRIBE_KEYS
    if unknown:
        raise ValueError(f"unknown subscribe field(s) {sorted(unknown)}: expected 'badges' and/or 'types'")
    return Subscribe(_badges(spec.get("badges")), _types(spec.get("types")))


def _badges(value: object) -> frozenset[str] | None:
    if value is None:
        return None
    if not isinstance(value, list):
        raise ValueError('"badges" must be a list of DevEUIs or null')
    if len(value) > MAX_SUBSCRIBED_BADGES:
        raise ValueError(f'"badges" lists more than {MAX_SUBSCRIBED_BADGES} badges')
    bad = [item for item in value if not is_dev_eui(item)]
    if bad:
        raise ValueError(f'"badges" must be DevEUIs (16 hex digits), got {json.dumps(bad[0])}')
    return frozenset(item.lower() for item in value)


def _types(value: object) -> frozenset[str] | None:
    if value is None:
        return None
    if not isinstance(value, list) or not all(isinstance(item, str) for item in value):
        raise ValueError(f'"types" must be a list of {sorted(MESSAGE_TYPES)} or null')
    unknown = set(value) - MESSAGE_TYPES
    if unknown:
        raise ValueError(f'unknown type(s) {sorted(unknown)}: expected {sorted(MESSAGE_TYPES)}')
    return frozenset(value)


def _requested_facility(websocket: WebSocket) -> int | None:
    raw = websocket.query_params.get("facility")
    if raw is None or raw == "":
        return None
    try:
        value = int(raw)
    except ValueError:
        raise WebSocketException(status.WS_1008_POLICY_VIOLATION, "?facility= must be an integer") from None
    if value < 1:
        raise WebSocketException(status.WS_1008_POLICY_VIOLATION, "?facility= must be positive")
    return value


def key_is_active(session_factory: sessionmaker[Session], key_id: int) -> bool:
    with session_factory() as session:
        key = session.get(ApiKey, key_id)
        return key is not None and key.revoked_at is None


def _scope(principal: Principal, requested: int | None) -> int | None:
    try:
        return facility_scope(principal, requested)
    except HTTPException as error:  # another facility: as unknown as a wrong token (no leak)
        raise WebSocketException(status.WS_1008_POLICY_VIOLATION, str(error.detail)) from None


class _Connection:
    """One accepted stream: a sender draining the subscription and a receiver handling requests."""

    def __init__(self, websocket: WebSocket, hub: LiveHub, subscription: Subscription, principal: Principal) -> None:
        self.websocket = websocket
        self.hub = hub
        self.subscription = subscription
        self.principal = principal
        self._send_lock = asyncio.Lock()  # positions and replies come from two tasks

    async def send(self, text: str) -> None:
        async with self._send_lock:
            await self.websocket.send_text(text)

    async def reply(self, body: dict[str, Any]) -> None:
        await self.send(json.dumps(body, separators=(",", ":")))

    async def send_messages(self) -> None:
        while True:
            message = await self.subscription.get()
            if message is None:
                return  # the hub closed it (shutdown)
            await self.send(message.text)

    async def receive_requests(self) -> None:
        while True:
            frame = await self.websocket.receive()
            if frame["type"] == "websocket.disconnect":
                return
            text = frame.get("text")
            if text is None:
                await self.reply({"type": "error", "detail": "send JSON text messages, not binary"})
                continue
            try:
                request = parse_client_message(text)
            except ValueError as exc:
                await self.reply({"type": "error", "detail": str(exc)})
                continue
            if isinstance(request, Ping):
                await self.reply({"type": "pong", "ping": request.payload})
                continue
            if isinstance(request, Auth):
                await self.reply({"type": "error", "detail": "already authenticated"})
                continue
            new_filter = self.subscription.filter.narrowed(request.badges, request.types)
            self.hub.resubscribe(self.subscription, new_filter)
            await self.reply({
                "type": "subscribed",
                "facility_id": new_filter.facility_id,
                "badges": None if new_filter.badges is None else sorted(new_filter.badges),
                "types": sorted(new_filter.types),
            })

    async def watch_key(self) -> None:
        """Return once the key has been revoked (or deleted); a database hiccup keeps the stream."""
        session_factory = self.websocket.app.state.session_factory
        while True:
            await asyncio.sleep(KEY_RECHECK_S)
            try:
                if not await run_in_threadpool(key_is_active, session_factory, self.principal.key_id):
                    return
            except SQLAlchemyError:
                log.warning("live: key re-check failed; keeping the stream", exc_info=True)

    async def run(self) -> tuple[int, str] | None:
        """Serve until one side ends; the close (code, reason) still to send, None if the client left."""
        sender = asyncio.create_task(self.send_messages(), name="live-send")
        receiver = asyncio.create_task(self.receive_requests(), name="live-receive")
        watcher = asyncio.create_task(self.watch_key(), name="live-key")
        done, pending = await asyncio.wait({sender, receiver, watcher}, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in pending:
            with suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError, OSError):
                await task
        for task in done:
            error = task.exception()
            if error is not None and not isinstance(error, WebSocketDisconnect | RuntimeError | OSError):
                raise error  # a bug: let Starlette log it and close the socket
            if error is not None:
                return None  # the socket is gone
        if watcher in done:
            log.info("live stream of a revoked key closed", extra={"key_id": self.principal.key_id})
            return status.WS_1008_POLICY_VIOLATION, "API key revoked"
        if sender in done:
            return _GOING_AWAY, "server shutting down"
        return None


_AUTH_FIRST = 'send {"auth": "<token>"} as the first message (or the token in the handshake)'


async def _first_message_token(websocket: WebSocket) -> str | None:
    """The token of the ``{"auth": "<token>"}`` first message of an accepted stream; 1008 for any
    other first message or none within :data:`AUTH_TIMEOUT_S`; None if the client left."""
    try:
        text = await asyncio.wait_for(websocket.receive_text(), AUTH_TIMEOUT_S)
        request = parse_client_message(text)
    except WebSocketDisconnect:
        return None
    except TimeoutError:
        raise WebSocketException(status.WS_1008_POLICY_VIOLATION, f"no token: {_AUTH_FIRST}") from None
    except (ValueError, KeyError):  # KeyError: a binary frame has no "text"
        request = None
    if not isinstance(request, Auth):
        raise WebSocketException(status.WS_1008_POLICY_VIOLATION, _AUTH_FIRST)
    return request.token


@router.websocket("/live")
async def live_stream(websocket: WebSocket) -> None:
    """Stream positions (and alerts) of the key's facility; see the module docstring."""
    app = websocket.app
    requested = _requested_facility(websocket)
    by_message = not websocket_token(websocket)
    if by_message:
        await websocket.accept()
        token = await _first_message_token(websocket)
        if token is None:
            return
        principal = await run_in_threadpool(authenticate_websocket, websocket, "manager", "admin", token=token)
    else:
        principal = await run_in_threadpool(authenticate_websocket, websocket, "manager", "admin")
    facility_id = _scope(principal, requested)
    await run_in_threadpool(
        record_access, app.state.session_factory, principal, action="live", facility_id=facility_id,
        detail={"stream": "live", "all_facilities": facility_id is None},
    )
    hub: LiveHub = app.state.live
    # Subscribed before the handshake completes (or before ``authenticated``): a client that is
    # connected misses nothing.
    subscription = hub.subscribe(LiveFilter(facility_id=facility_id))
    try:
        if by_message:
            await websocket.send_text(json.dumps({"type": "authenticated", "facility_id": facility_id}))
        else:
            await websocket.accept()
        log.info("live stream opened", extra={"key_id": principal.key_id, "facility_id": facility_id})
        close = await _Connection(websocket, hub, subscription, principal).run()
        if close is not None:
            with suppress(RuntimeError, OSError, WebSocketDisconnect):
                await websocket.close(code=close[0], reason=close[1])
    finally:
        hub.unsubscribe(subscription)
        log.info(
            "live stream closed",
            extra={"key_id": principal.key_id, "sent": subscription.delivered, "dropped": subscription.dropped},
        )
