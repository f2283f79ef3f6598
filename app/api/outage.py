"""A database outage seen from HTTP: 503 with ``Retry-After``, never a 500 and never a hang.

Any route whose database connection fails (refused, reset by a restart, a pool that cannot hand
out a connection in time) answers 503 (:func:`database_unavailable`): an outage is the client's
cue to retry, not a bug.

The ingest webhooks get a deadline on top.

A stalled database (SIGSTOP, a partition, a full disk) does not refuse connections, it stops
answering: the request's thread waits inside the driver, and a network server would wait into its
own timeout and count the webhook as failed without knowing whether we took it. A request still
running after ``deadline_s`` makes this middleware ask the database (the readiness check,
``Readiness.database_stalled``, over ``probe_s``): if it answers, the request is merely slow (a
first filter step compiling its kernels, a busy machine) and is left to finish; if not, the
middleware answers 503 itself while the request goes on in the background. Should it commit after
all, the network server's retry is recognised as a duplicate, so "2xx means stored" still holds.

"Does not answer" means the database's silence, not our slowness: a server whose CPU is saturated
runs the check late and reads its answer late, and answered 503 "database not answering" while it
was storing uplinks (issue 11's soak), which a network server takes as a failed delivery. The
Things Stack counts a 503 exactly as it counts its own timeout (5 s by default; any answer outside
200-299 is a failure, retried only by The Things Stack Cloud's optional retry queue, minutes
later, and counted toward disabling the webhook where health checks are configured); ChirpStack's
HTTP integration has a 5-s timeout and never retries. A late 2xx within that timeout is a
delivered uplink, a 503 a lost one. So the check waits for the database itself: it is stalled only
when its query has waited ``probe_s`` *and* nothing else of this process got an answer from the
database meanwhile (a busy server's batches keep committing).
(A thread blocked in the driver cannot be cancelled; the request is left to finish in its task and
its response dropped.) The request runs in the middleware's own task and a timer starts that check
only at the deadline, so a request that finishes in time pays one timer.
"""

from __future__ import annotations

import asyncio
import logging

from fastapi import Request
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger(__name__)

RETRY_AFTER_S = 5
_BODY = b'{"detail":"database not answering, retry later"}'


async def database_unavailable(request: Request, error: Exception) -> JSONResponse:
    """The exception handler of ``OperationalError`` and the pool's ``TimeoutError``."""
    log.error("database unavailable", extra={"path": request.url.path, "error": type(error).__name__})
    return JSONResponse({"detail": "database unavailable, retry later"}, status_code=503,
                        headers={"Retry-After": str(RETRY_AFTER_S)})


class DeadlineMiddleware:
    def __init__(self, app: ASGIApp, *, path_prefix: str, deadline_s: float, probe_s: float) -> None:
        self.app = app
        self.path_prefix = path_prefix
        self.deadline_s = deadline_s
        self.probe_s = probe_s
        self._checks: set[asyncio.Future[None]] = set()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if not scope["path"].startswith(self.path_prefix):
            await self._outage_as_503(scope, receive, send)
            return
        started = False
        late = False
        finished = False

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if late:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        async def past_deadline() -> None:
            """The request is still running at its deadline: 503 unless the database answers."""
            nonlocal late
            problem = await scope["app"].state.readiness.database_stalled(self.probe_s)
            if problem is None or finished or started:
                return
            late = True
            log.error("ingest past its deadline, database not usable: answered 503",
                      extra={"path": scope["path"], "deadline_s": self.deadline_s, "problem": problem})
            await send({"type": "http.response.start", "status": 503, "headers": [
                (b"content-type", b"application/json"), (b"retry-after", str(RETRY_AFTER_S).encode()),
                (b"content-length", str(len(_BODY)).encode()),
            ]})
            await send({"type": "http.response.body", "body": _BODY})

        checks: list[asyncio.Future[None]] = []

        def at_deadline() -> None:
            if not (finished or started):
                check = asyncio.ensure_future(past_deadline())
                self._checks.add(check)  # referenced until it finishes
                check.add_done_callback(self._checks.discard)
                checks.append(check)

        # The request runs in this task; a timer starts the check only if it is still running at
        # its deadline (a task and an asyncio.wait per request cost ~35 us, 4 % of a webhook).
        deadline = asyncio.get_running_loop().call_later(self.deadline_s, at_deadline)
        try:
            await self._outage_as_503(scope, receive, guarded_send)
        except Exception as error:
            if not late:
                raise
            log.warning("ingest past its deadline failed afterwards", extra={"error": repr(error)})
        finally:
            finished = True
            deadline.cancel()
            if not late:  # answered meanwhile: its check need not wait on (the database's own check goes on)
                for check in checks:
                    check.cancel()

    async def _outage_as_503(self, scope: Scope, receive: Receive, send: Send) -> None:
        """A database error raised by a middleware (outside the exception handlers) before the
        response started: 503 too."""
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except (OperationalError, PoolTimeoutError) as error:
            if started:
                raise
            response = await database_unavailable(Request(scope), error)
            await response(scope, receive, send)
