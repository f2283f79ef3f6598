"""The FastAPI application: wiring of settings, database, pipeline, routers, startup and shutdown.

``create_app`` applies no migrations (``badgetrack serve``/``demo`` do, before starting it), so
that tests and tools can point it at any already-migrated database. Startup makes sure the
default facility and the bootstrap keys of the environment exist, and starts the retention job
and the webhook delivery worker.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.access.auth import Principal
from app.access.key_cache import KeyCache
from app.access.keys import ensure_bootstrap_key
from app.alerts.offline import OfflineChecker
from app.api.body_guard import BodyGuardMiddleware
from app.api.dashboard import mount_dashboard
from app.api.outage import DeadlineMiddleware, database_unavailable
from app.api.readiness import Readiness
from app.db.engine import make_engine, make_session_factory, writer_engine
from app.evacuations.watch import MusterWatch
from app.notify.dispatch import AlertDispatcher
from app.notify.downlinks import DownlinkSender
from app.notify.live import LiveHub
from app.notify.mqtt import MqttOptions
from app.notify.push_policy import PushPolicy
from app.notify.webhooks.worker import WebhookWorker
from app.pipeline.facilities import ensure_default_facility
from app.pipeline.group_commit import GroupCommit
from app.pipeline.ingest import Pipeline
from app.settings import Settings, get_settings
from app.tracks.retention import RetentionJob

log = logging.getLogger(__name__)

# FastAPI's native OpenTelemetry (FastAPI >= 0.16x) asks OpenTelemetry's global providers on every
# request whether anything listens (8.5 us per request here, ~1 % of a webhook's server CPU;
# docs/storage.md). badgetrack publishes Prometheus metrics and no traces: off where it exists.
_NO_NATIVE_TELEMETRY: dict[str, Any] = (
    {"telemetry": {"tracing": False, "metrics": False, "logs": False}}
    if "telemetry" in inspect.signature(FastAPI.__init__).parameters else {}
)

API_PREFIX = "/api/v1"

OPENAPI_TAGS = [
    {"name": "badges", "description": "Badges, their latest fused position and filter health."},
    {"name": "tracks", "description": "Fused tracks as GeoJSON, GPX 1.1 or CSV (streamed)."},
    {"name": "positions", "description": "Where every badge was at an instant."},
    {"name": "uplinks", "description": "The raw uplink archive and decode errors."},
    {"name": "facilities", "description": "Facilities (tenants): operators manage them, members read their own."},
    {"name": "keys", "description": "API keys of a facility (admin) or of the deployment (operator)."},
    {"name": "audit", "description": "Who read whose location, and when."},
    {"name": "ingest", "description": "Network-server webhooks."},
    {"name": "geofences", "description": "Restricted, permitted and muster zones of a facility."},
    {"name": "evacuations", "description": "Muster boards of evacuations: who is safe, in danger, unknown."},
    {"name": "alerts", "description": "Geofence, panic, battery and offline alerts, newest first."},
    {"name": "subscriptions", "description": "Outgoing alert webhooks of a facility, signed (admin)."},
]


def bootstrap(app: FastAPI) -> None:
    """Default facility and bootstrap keys; idempotent, so every restart may run it.

    Two processes starting at once (several workers) may both insert the same bootstrap key;
    the loser's unique violation is retried once, and then finds the winner's row.
    """
    try:
        _bootstrap_once(app)
    except IntegrityError:
        log.info("bootstrap raced another process; retrying")
        _bootstrap_once(app)


def _bootstrap_once(app: FastAPI) -> None:
    settings: Settings = app.state.settings
    # The writer lock up front on SQLite: two workers starting at once both read, then write, and
    # a deferred transaction's upgrade fails at once with "database is locked" (no busy wait).
    with make_session_factory(writer_engine(app.state.engine))() as session:
        facility = ensure_default_facility(session, settings)
        wanted = [
            ("operator", settings.operator_token, None),
            ("admin", settings.admin_token, facility.id),
            ("ingest", settings.ingest_token, None),  # the deployment's integration: every facility
        ]
        for role, token, facility_id in wanted:
            if token:
                ensure_bootstrap_key(session, role=role, token=token, facility_id=facility_id)
        session.commit()
        app.state.default_facility_id = facility.id


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Start the process resources ``create_app`` made, and stop and close each of them at shutdown
    (the alert dispatcher before the downlink sender it sends through)."""
    state = app.state
    bootstrap(app)
    # Before the first request: uvicorn serves only once the lifespan has started.
    state.pipeline.warm_up()
    state.retention_job.start()
    state.webhook_worker.start()
    state.live.start(asyncio.get_running_loop())
    state.offline_checker.start()
    state.muster_watch.start()
    try:
        yield
    finally:
        state.group_commit.close()  # what the last requests handed in is committed first
        state.readiness.close()
        state.muster_watch.stop()
        state.offline_checker.stop()
        state.live.stop()
        state.alert_dispatcher.close()
        state.downlink_sender.close()
        state.webhook_worker.stop()
        state.retention_job.stop()
        state.engine.dispose()


class CatchAllMiddleware:
    """Answers 500 for an unexpected exception and logs it once, keeping the connection usable.

    Only real bugs get here: every expected failure is an HTTPException or a validation error.
    (Starlette's own ``Exception`` handler re-raises after answering, which makes uvicorn log it
    again and drop the keep-alive connection.) A failure after the response started can only be
    logged: the status line is already sent.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception:
            log.exception("unhandled error", extra={"method": scope.get("method"), "path": scope.get("path")})
            if started:
                raise
            response = JSONResponse(status_code=500, content={"detail": "internal error"})
            await response(scope, receive, send)


def _route_roles(dependant: Dependant) -> tuple[str, ...] | None:
    """The roles of the ``require_role`` dependency somewhere in a route's dependency tree."""
    roles = getattr(dependant.call, "allowed_roles", None)
    if roles is not None:
        return tuple(roles)
    for sub in dependant.dependencies:
        found = _route_roles(sub)
        if found is not None:
            return found
    return None


def _install_openapi(app: FastAPI, routers: list[APIRouter]) -> None:
    """OpenAPI with each operation's allowed roles as ``x-roles`` (and in its description).

    The auth matrix test reads ``x-roles``, so a route that forgets ``require_role`` has none
    and fails that test instead of going unnoticed.
    """

    def annotate(schema: dict[str, Any], path: str, route: APIRoute) -> None:
        roles = _route_roles(route.dependant)
        if roles is None:
            return
        for method in route.methods or ():
            operation = schema.get("paths", {}).get(path, {}).get(method.lower())
            if operation is not None:
                operation["x-roles"] = list(roles)
                note = f"Roles: {', '.join(roles)}."
                operation["description"] = f"{operation.get('description', '').strip()}\n\n{note}".strip()

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title, version=app.version, summary=app.summary, description=app.description,
            routes=app.routes, tags=app.openapi_tags,
        )
        for router in routers:  # mounted under API_PREFIX; route paths include the router's own prefix
            for route in router.routes:
                if isinstance(route, APIRoute) and route.include_in_schema:
                    annotate(schema, API_PREFIX + route.path_format, route)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the application for ``settings`` (default: from the environment)."""
    from app.api.routers import (
        alerts,
        audit,
        badges,
        basemap,
        downlinks,
        evacuate,
        evacuations,
        facilities,
        geofences,
        health,
        keys,
        live,
        me,
        positions,
        subscriptions,
        tracks,
        uplinks,
    )
    from app.receive import routes as ingest

    settings = settings or get_settings()
    engine = make_engine(settings.database_url)
    session_factory = make_session_factory(engine)

    app = FastAPI(
        title="badgetrack",
        version="1.0.0",
        summary="Smart Badge backend: LoRaWAN ingestion, fused PDR/GNSS tracks, facilities.",
        description=(
            "All routes need `Authorization: Bearer <API key>`. Roles: `operator` (the deployment's "
            "staff, every facility), `admin` (everything in its facility), `manager` (reads badges "
            "and tracks of its facility), `ingest` (the ingest webhooks only). Objects of another "
            "facility answer 404. Times are RFC 3339 UTC; GeoJSON coordinates are `[lon, lat]`."
        ),
        openapi_tags=OPENAPI_TAGS,
        lifespan=_lifespan,
        **_NO_NATIVE_TELEMETRY,
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.session_factory = session_factory
    app.state.key_cache = KeyCache[Principal](settings.key_cache_ttl_s)  # app/access/key_cache.py
    app.state.pipeline = Pipeline(session_factory, settings)
    # The ingest webhooks go through it: concurrent uplinks share one transaction (app/pipeline/group_commit.py).
    app.state.group_commit = GroupCommit.from_pipeline(app.state.pipeline)
    app.state.live = LiveHub.from_settings(settings)  # GET /api/v1/live; ingest publishes to it
    # The push URLs of TTS webhooks are checked when stored (app/receive/routes.py) and when followed.
    app.state.push_policy = PushPolicy.from_settings(settings)
    app.state.downlink_sender = DownlinkSender(mqtt=MqttOptions.from_settings(settings),
                                               push_policy=app.state.push_policy)
    app.state.alert_dispatcher = AlertDispatcher(
        app.state.live, session_factory, app.state.downlink_sender, downlinks=settings.alert_downlinks
    )
    app.state.retention_job = RetentionJob(session_factory, settings)
    app.state.webhook_worker = WebhookWorker(session_factory, settings)
    app.state.offline_checker = OfflineChecker(
        session_factory, settings.offline_check_interval_s, app.state.alert_dispatcher.dispatch
    )
    app.state.readiness = Readiness(engine, {  # GET /readyz, and the ingest deadline's database probe
        "retention": app.state.retention_job.alive, "offline-checker": app.state.offline_checker.alive,
        "webhooks": app.state.webhook_worker.alive,
    })
    # Running evacuations' boards, recorded and streamed (app/evacuations/watch.py).
    app.state.muster_watch = MusterWatch(engine, app.state.live, settings.muster_interval_s)
    app.add_middleware(CatchAllMiddleware)
    # Authenticates and bounds request bodies before anything reads them.
    app.add_middleware(BodyGuardMiddleware, api_prefix=API_PREFIX, ingest_prefix=f"{API_PREFIX}/ingest/",
                       route_limits={"/site-plan": basemap.MAX_PLAN_BYTES})
    # Outermost: a database outage met anywhere inside (the body guard's key lookup too) is a 503.
    app.add_middleware(DeadlineMiddleware, path_prefix=f"{API_PREFIX}/ingest/", deadline_s=settings.ingest_deadline_s,
                       probe_s=settings.ingest_probe_s)
    for outage in (OperationalError, PoolTimeoutError):
        app.add_exception_handler(outage, database_unavailable)

    # The ingest webhooks first: routes are matched in order, and they are nearly every request.
    routers = [m.router for m in (ingest, badges, tracks, positions, uplinks, facilities, keys, audit, downlinks, live)]
    routers += [geofences.router, alerts.router, subscriptions.router, evacuate.router]
    routers += [evacuations.router, basemap.router, me.router]
    for router in routers:
        app.include_router(router, prefix=API_PREFIX)
    _install_openapi(app, routers)
    app.include_router(health.router)  # /healthz, /readyz, /metrics: no token, not in the API document
    mount_dashboard(app)
    return app
