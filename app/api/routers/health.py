"""Operational endpoints at the root, outside the versioned API and its OpenAPI document:
``/healthz`` (liveness), ``/readyz`` (readiness, ``app.api.readiness``) and ``/metrics``
(Prometheus text format, ``app.common.metrics``).

Liveness touches nothing but the event loop, so that a database outage makes the process
unready (taken out of the load balancer) but never "dead" (restarted in a loop by the
orchestrator, which would not bring the database back).
"""

from __future__ import annotations

import hmac

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.responses import JSONResponse

from app.common import metrics

router = APIRouter(include_in_schema=False)


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz")
async def readyz(request: Request) -> JSONResponse:
    problems = await request.app.state.readiness.problems()
    if problems:
        return JSONResponse({"status": "unavailable", "problems": problems}, status_code=503,
                            headers={"Retry-After": "5"})
    return JSONResponse({"status": "ready"})


def metrics_authorised(token: str | None, authorization: str | None) -> bool:
    """Open without a configured token; otherwise ``Authorization: Bearer <token>`` (constant time)."""
    if token is None:
        return True
    scheme, _, presented = (authorization or "").partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(presented.strip().encode(), token.encode())


@router.get("/metrics")
async def prometheus_metrics(request: Request) -> Response:
    if not metrics_authorised(request.app.state.settings.metrics_token, request.headers.get("authorization")):
        raise HTTPException(401, "metrics need the bearer token of BADGETRACK_METRICS_TOKEN",
                            headers={"WWW-Authenticate": "Bearer"})
    return Response(metrics.render(), media_type=metrics.CONTENT_TYPE)
