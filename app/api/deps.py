"""Dependencies shared by the routers: database sessions, the downlink sender, common error responses,
bounded types."""

from __future__ import annotations

import unicodedata
from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import Query, Request
from pydantic import AfterValidator, BaseModel, Field
from sqlalchemy.orm import Session

from app.db.engine import writer_engine
from app.notify.downlinks import DownlinkSender


class ErrorResponse(BaseModel):
    """Every 4xx answer: a human-readable reason (422 validation errors carry a list instead)."""

    detail: Any = Field(examples=["badge not found"])


def _text(value: str) -> str:
    """Names and labels: no control characters (PostgreSQL text cannot even hold NUL)."""
    if any(unicodedata.category(char) in ("Cc", "Cs") for char in value):
        raise ValueError("must not contain control characters or unpaired surrogates")
    return value


# A str for names and labels stored in the database.
Text = Annotated[str, AfterValidator(_text)]


_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def get_session(request: Request) -> Iterator[Session]:
    """One session per request; routes commit what they change, the rest is rolled back.

    A write request's transaction takes SQLite's writer lock when it begins (``writer_engine``:
    BEGIN IMMEDIATE, waiting up to the busy timeout): a deferred one that reads and then writes
    fails at once when another writer (the ingest, the offline checker) committed in between.
    Reads stay deferred; PostgreSQL is unaffected.
    """
    factory = request.app.state.session_factory
    writing = request.method not in _SAFE_METHODS
    with factory(bind=writer_engine(request.app.state.engine)) if writing else factory() as session:
        yield session


def downlink_sender(request: Request) -> DownlinkSender:
    """The process's downlink sender, created and closed by the application."""
    sender: DownlinkSender = request.app.state.downlink_sender
    return sender


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries for the 4xx codes a route can answer."""
    descriptions = {
        400: "Invalid request (a message says what)",
        401: "Missing, unknown or revoked API key",
        403: "The key's role may not do this",
        404: "Not found (or belongs to another facility)",
        409: "Conflicts with an existing object",
        413: "The request body is too large",
        415: "The request body is not of a type the route takes",
        422: "Invalid parameters or body",
    }
    return {code: {"model": ErrorResponse, "description": descriptions[code]} for code in codes}


AUTH_ERRORS = error_responses(401, 403)

# Database integer columns are 32-bit: bounding ids in the schema turns an absurd id into a 422
# instead of a driver overflow.
MAX_ID = 2**31 - 1
FacilityFilter = Annotated[
    int | None,
    Query(ge=1, le=MAX_ID, description="operators: only this facility (others: their own, or 404)"),
]
