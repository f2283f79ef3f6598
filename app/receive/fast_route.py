"""The webhooks' route class: the signature FastAPI reads (OpenAPI, ``x-roles``, 401/403 as
declared), its arguments found per request without FastAPI's dependency solver.

Every uplink is one webhook request, and FastAPI's per-request machinery was a measurable share of
it: solving the route's two dependency levels (``require_role`` and, inside it, the bearer
scheme) cost ~35 us per request in-process (a route with them 89 us, the same route without 53
us), ~17 us a level whatever the dependency does, and then the returned model is validated again
before it is serialised. ``IngestRoute`` builds, once per route, a plan of what the endpoint
takes, and per request calls the very same functions FastAPI would call in the same order (the
bearer scheme, then the role dependency, which raises the same 401/403), reads the query
parameters as FastAPI reads them (the last value of a repeated one) and answers the endpoint's
model as FastAPI's fast path serialises it (pydantic's JSON, ``application/json``): the same
answer bytes and headers.

Only what the plan understands takes this path: a ``Request`` parameter, optional ``str`` query
parameters, and dependencies that are a ``require_role`` dependency over the bearer scheme. A
route with anything else (a body, path or header parameters, another dependency, background
tasks) is handed to FastAPI's own handler, so a route that grows one keeps working as before,
only not faster. ``app.dependency_overrides`` are not consulted on this path (nothing overrides
the webhooks' authentication; the tests authenticate with real keys).
"""

from __future__ import annotations

import inspect
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any

import fastapi.routing
from fastapi import Request, Response
from fastapi.datastructures import DefaultPlaceholder
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security import HTTPBearer
from pydantic import BaseModel

_Resolver = Callable[[Request], Awaitable[Any]]


@dataclass(frozen=True)
class _Plan:
    """How to find an endpoint's arguments in a request without solving its dependencies."""

    request_name: str | None
    queries: tuple[tuple[str, str], ...]  # (argument, query parameter), optional str, default None
    dependencies: tuple[tuple[str, _Resolver], ...]  # (argument, its resolver), in declared order

    async def arguments(self, request: Request) -> dict[str, Any]:
        values: dict[str, Any] = {}
        for name, resolve in self.dependencies:  # FastAPI solves dependencies first, too
            values[name] = await resolve(request)
        if self.queries:
            query = request.query_params
            for name, alias in self.queries:
                values[name] = query.get(alias)
        if self.request_name is not None:
            values[self.request_name] = request
        return values


def _only(dependant: Dependant, *, request: bool) -> bool:
    """``dependant`` takes nothing but (if ``request``) the request, its query parameters and
    its sub-dependencies."""
    if dependant.path_params or dependant.header_params or dependant.cookie_params or dependant.body_params:
        return False
    specials = (dependant.websocket_param_name, dependant.http_connection_param_name, dependant.response_param_name,
                dependant.background_tasks_param_name, dependant.security_scopes_param_name)
    if any(name is not None for name in specials):
        return False
    return request or dependant.request_param_name is None


def _role_resolver(dependant: Dependant) -> _Resolver | None:
    """The resolver of a ``require_role`` dependency (``app.access.auth``): it takes the request
    and the bearer scheme's credentials, nothing else; None for any other dependency."""
    call = dependant.call
    if getattr(call, "allowed_roles", None) is None or dependant.query_params or not _only(dependant, request=True):
        return None
    if len(dependant.dependencies) != 1:
        return None
    bearer = dependant.dependencies[0]
    if not isinstance(bearer.call, HTTPBearer) or bearer.dependencies or bearer.name is None:
        return None
    scheme, credentials_name, request_name = bearer.call, bearer.name, dependant.request_param_name
    role_call: Callable[..., Awaitable[Any]] = call  # type: ignore[assignment]

    async def resolve(request: Request) -> Any:
        arguments: dict[str, Any] = {credentials_name: await scheme(request)}
        if request_name is not None:
            arguments[request_name] = request
        return await role_call(**arguments)

    return resolve


def _optional_str(field: Any) -> bool:
    info = field.field_info
    return bool(info.annotation == (str | None) and not info.is_required() and info.default is None)


def plan_of(dependant: Dependant) -> _Plan | None:
    """The plan of an endpoint's dependant, or None where FastAPI's own solver is needed."""
    if not _only(dependant, request=True) or not all(_optional_str(field) for field in dependant.query_params):
        return None
    dependencies: list[tuple[str, _Resolver]] = []
    for sub in dependant.dependencies:
        resolver = _role_resolver(sub)
        if resolver is None or sub.name is None:
            return None
        dependencies.append((sub.name, resolver))
    return _Plan(dependant.request_param_name, tuple((field.name, field.alias) for field in dependant.query_params),
                 tuple(dependencies))


def _effective_dependant(route: APIRoute) -> Dependant:
    """The dependant FastAPI would solve for ``route``: its own, or (FastAPI versions that build
    a handler per inclusion of a router) the inclusion's, which adds the dependencies given to
    ``include_router``; with any, :func:`plan_of` declines and FastAPI's handler is used."""
    var = getattr(fastapi.routing, "_effective_route_context_var", None)
    context = var.get() if var is not None else None
    if context is not None and getattr(context, "original_route", None) is route:
        dependant = getattr(context, "dependant", None)
        if isinstance(dependant, Dependant):
            return dependant
    return route.dependant


class IngestRoute(APIRoute):
    """An ``APIRoute`` whose handler follows :func:`plan_of` when the endpoint fits it (see the
    module docstring) and returns a pydantic model (its ``response_model``) or a ``Response``."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        dependant = _effective_dependant(self)
        plan = plan_of(dependant)
        model = self.response_model
        endpoint = dependant.call
        if plan is None or not isinstance(model, type) or not issubclass(model, BaseModel) or endpoint is None \
                or not inspect.iscoroutinefunction(endpoint) or not isinstance(self.response_class, DefaultPlaceholder):
            return super().get_route_handler()
        status_code = self.status_code or 200
        call: Callable[..., Awaitable[Any]] = endpoint

        async def handler(request: Request) -> Response:
            result = await call(**await plan.arguments(request))
            if isinstance(result, Response):
                return result
            if not isinstance(result, model):
                raise TypeError(f"{self.path}: the endpoint returned {type(result).__name__}, not {model.__name__}")
            return Response(content=result.model_dump_json(by_alias=True), status_code=status_code,
                            media_type="application/json")

        return handler
