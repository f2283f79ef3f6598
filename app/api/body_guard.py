"""Request bodies: authenticated before they are read, bounded, and strict JSON.

FastAPI reads (and buffers) a route's whole body before it solves the route's dependencies, the
authentication among them, so anyone could make the server hold four 100 MB bodies without a
key. This ASGI middleware runs first:

1. A request that carries a body (``Content-Length`` > 0 or chunked) to the API is
   authenticated from its ``Authorization`` header before a byte of the body is read: 401 as
   every route answers it. The principal is left in the request state, so the route's own
   ``require_role`` does not look the key up again (app/access/auth.py).
2. Bodies are capped: ``BADGETRACK_MAX_INGEST_BODY_BYTES`` on the ingest webhooks, a route's
   own cap where the application names one (``route_limits``: path suffix -> bytes, the site
   plan upload), ``BADGETRACK_MAX_BODY_BYTES`` everywhere else. A larger ``Content-Length`` is 413 at once; a
   chunked body is counted as it arrives and 413 once it passes the cap.
3. A JSON body of an API route (not the ingest webhooks, which answer 400 in their own terms) is
   read here, up to the cap, and refused with 422 when it is not strict JSON
   (app/common/strict_json.py: NaN/Infinity, lone surrogates, NUL, nesting too deep); the route
   then reads the same bytes.

WebSockets and bodiless requests pass untouched.
"""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.access.auth import authenticate, cached_principal, remember_principal
from app.common.strict_json import JsonRefused, loads_strict
from app.settings import Settings


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(status_code=413, detail=f"body larger than {limit} bytes")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key.lower() == name:
            return bytes(value).decode("latin-1")
    return None


def _bearer_token(scope: Scope) -> str | None:
    scheme, _, credentials = (_header(scope, b"authorization") or "").partition(" ")
    return credentials.strip() or None if scheme.lower() == "bearer" else None


def _is_json(content_type: str | None) -> bool:
    """What FastAPI parses as JSON: no content type, ``application/json`` or ``*/*+json``."""
    if not content_type:
        return True
    media = content_type.split(";")[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


class BodyGuardMiddleware:
    """See the module docstring; ``api_prefix`` is where authentication and strict JSON apply."""

    def __init__(
        self, app: ASGIApp, *, api_prefix: str, ingest_prefix: str, route_limits: dict[str, int] | None = None
    ) -> None:
        self.app = app
        self.api_prefix = api_prefix
        self.ingest_prefix = ingest_prefix
        self.route_limits = route_limits or {}

    def _limit(self, path: str, settings: Settings) -> int:
        if path.startswith(self.ingest_prefix):
            return settings.max_ingest_body_bytes
        own = [limit for suffix, limit in self.route_limits.items() if path.endswith(suffix)]
        return own[0] if own else settings.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _header(scope, b"content-length")
        chunked = "chunked" in (_header(scope, b"transfer-encoding") or "").lower()
        if not chunked and (declared is None or declared.strip() in ("", "0")):
            await self.app(scope, receive, send)
            return
        path: str = scope.get("path", "")
        settings: Settings = scope["app"].state.settings
        ingest = path.startswith(self.ingest_prefix)
        limit = self._limit(path, settings)
        if path.startswith(self.api_prefix):
            token = _bearer_token(scope)
            try:
                cache = scope["app"].state.key_cache  # a hit: no database, no thread hop
                principal = cached_principal(cache, token)
                if principal is None:
                    principal = await run_in_threadpool(authenticate, scope["app"].state.session_factory, token, cache)
            except HTTPException as error:
                await _answer(scope, receive, send, error)
                return
            remember_principal(scope.setdefault("state", {}), token, principal)
        if declared is not None and declared.strip().isdigit() and int(declared) > limit:
            await _answer(scope, receive, send, BodyTooLarge(limit))
            return
        if path.startswith(self.api_prefix) and not ingest and _is_json(_header(scope, b"content-type")):
            try:
                body = await _read_capped(receive, limit)
                loads_strict(body)
            except BodyTooLarge as error:
                await _answer(scope, receive, send, error)
                return
            except JsonRefused as error:
                await _answer(scope, receive, send, _invalid_json(error))
                return
            await self.app(scope, _replay(body, receive), send)
            return
        await self.app(scope, _capped(receive, limit), send)


async def _read_capped(receive: Receive, limit: int) -> bytes:
    data = bytearray()
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return bytes(data)  # client gone: the route sees an empty body and a disconnect
        data += message.get("body", b"")
        if len(data) > limit:
            raise BodyTooLarge(limit)
        if not message.get("more_body", False):
            return bytes(data)


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


def _capped(receive: Receive, limit: int) -> Receive:
    """``receive`` that raises 413 (an HTTPException, answered by FastAPI) once ``limit`` is passed."""
    seen = 0

    async def capped() -> Message:
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                raise BodyTooLarge(limit)
        return message

    return capped


def _invalid_json(error: JsonRefused) -> HTTPException:
    """A 422 shaped like FastAPI's validation errors, without the value (it cannot be printed)."""
    detail: list[dict[str, Any]] = [
        {"loc": ["body", *error.path], "msg": f"body {error.reason}", "type": "json_invalid"}
    ]
    return HTTPException(status_code=422, detail=detail)


async def _answer(scope: Scope, receive: Receive, send: Send, error: HTTPException) -> None:
    response = JSONResponse({"detail": error.detail}, status_code=error.status_code, headers=error.headers)
    await response(scope, receive, send)
