"""Dependencies shared by the routers: database sessions, the settings, common error responses."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from fastapi import Request
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session

from app.settings import Settings


class ErrorResponse(BaseModel):
    """Every 4xx answer: a human-readable reason (422 validation errors carry a list instead)."""

    detail: Any = Field(examples=["badge not found"])


def get_session(request: Request) -> Iterator[Session]:
    """One session per request; routes commit what they change, the rest is rolled back."""
    with request.app.state.session_factory() as session:
        yield session


def get_settings_dep(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries for the 4xx codes a route can answer."""
    descriptions = {
        400: "Invalid request (a message says what)",
        401: "Missing, unknown or revoked API key",
        403: "The key's role may not do this",
        404: "Not found (or belongs to another facility)",
        409: "Conflicts with an existing object",
        422: "Invalid parameters or body",
    }
    return {code: {"model": ErrorResponse, "description": descriptions[code]} for code in codes}


AUTH_ERRORS = error_responses(401, 403)
