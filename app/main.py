"""The FastAPI application: wiring of settings, database, pipeline, routers, startup and shutdown.

``create_app`` applies no migrations (``badgetrack serve``/``demo`` do, before starting it), so
that tests and tools can point it at any already-migrated database. Startup makes sure the
default facility and the bootstrap keys of the environment exist, and starts the retention job.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from app.db.engine import make_engine, make_session_factory
from app.keys import ensure_bootstrap_key
from app.retention import RetentionJob
from app.settings import Settings, get_settings

log = logging.getLogger(__name__)

API_PREFIX = "/api/v1"

OPENAPI_TAGS = [
    {"name": "badges", "description": "Badges, their latest fused position and filter health."},
    {"name": "tracks", "description": "Fused tracks as GeoJSON, GPX 1.1 or CSV (streamed)."},
    {"name": "positions", "description": "Where every badge was at an instant."},
    {"name": "uplinks", "description": "The raw uplink archive and decode errors."},
    {"name": "facilities", "description": "Facilities (tenants); operator only."},
    {"name": "keys", "description": "API keys of a facility (admin) or of the deployment (operator)."},
    {"name": "audit", "description": "Who read whose location, and when."},
    {"name": "ingest", "description": "Network-server webhooks."},
]


def bootstrap(app: FastAPI) -> None:
    """Default facility and bootstrap keys; idempotent, so every restart may run it."""
    from app.facilities import ensure_default_facility

    settings: Settings = app.state.settings
    with app.state.session_factory() as session:
        facility = ensure_default_facility(session, settings)
        wanted = [
            ("operator", settings.operator_token, None),
            ("admin", settings.admin_token, facility.id),
            ("ingest", settings.ingest_token, facility.id),
        ]
        for role, token, facility_id in wanted:
            if token:
                ensure_bootstrap_key(session, role=role, token=token, facility_id=facility_id)
        session.commit()
        app.state.default_facility_id = facility.id


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    bootstrap(app)
    job = RetentionJob(app.state.session_factory, app.state.settings)
    app.state.retention_job = job
    job.start()
    try:
        yield
    finally:
        job.stop()
        app.state.engine.dispose()


async def _unhandled(request: Request, exc: Exception) -> JSONResponse:
    # Only real bugs get here: every expected failure is an HTTPException or a validation error.
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return JSONResponse(status_code=500, content={"detail": "internal error"})


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the application for ``settings`` (default: from the environment)."""
    from app.pipeline import Pipeline
    from app.routes import audit, badges, downlinks, facilities, ingest, keys, positions, tracks, uplinks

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
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.session_factory = session_factory
    app.state.pipeline = Pipeline(session_factory, settings)
    app.add_exception_handler(Exception, _unhandled)

    for module in (badges, tracks, positions, uplinks, facilities, keys, audit, downlinks):
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(ingest.router, prefix=API_PREFIX)
    return app
