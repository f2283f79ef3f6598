"""Query parameters shared by the routers: times in a query string and time ranges."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import HTTPException, status
from pydantic import AfterValidator

from app.common.time import as_utc

# Badge clocks are Unix seconds (uint32 in the protocol): nothing exists before 1970, and a bound
# far ahead keeps every derived time (start = end - 24 h, at - timeout) inside datetime's range.
EARLIEST = datetime(1970, 1, 1, tzinfo=UTC)
LATEST = datetime(2200, 1, 1, tzinfo=UTC)


def _query_time(value: datetime) -> datetime:
    try:
        utc = as_utc(value)
    except OverflowError:  # e.g. 0001-01-01T00:00+14:00 has no UTC representation
        raise ValueError("time out of range") from None
    assert utc is not None
    if not EARLIEST <= utc < LATEST:
        raise ValueError("time must be between 1970-01-01 and 2200-01-01 (UTC)")
    return utc


# A time in a query string: RFC 3339 (no offset = UTC), returned aware in UTC, 1970 to 2200.
QueryTime = Annotated[datetime, AfterValidator(_query_time)]


def bad_request(detail: str) -> HTTPException:
    return HTTPException(status_code=status.HTTP_400_BAD_REQUEST, detail=detail)


def resolve_range(
    start: datetime | None, end: datetime | None, *, default: timedelta, maximum: timedelta
) -> tuple[datetime, datetime]:
    """``[start, end)`` with defaults end = now, start = end - ``default``; 400 when invalid.

    Arithmetic near datetime's limits (year 1 or 9999) overflows; that is a bad request, not a bug.
    """
    try:
        end_utc = as_utc(end) or datetime.now(UTC)
        start_utc = as_utc(start) or end_utc - default
    except OverflowError:
        raise bad_request("time out of range") from None
    if end_utc <= start_utc:
        raise bad_request("end must be after start")
    if end_utc - start_utc > maximum:
        raise bad_request(f"range longer than the maximum of {maximum.total_seconds() / 86400:g} days")
    return start_utc, end_utc
