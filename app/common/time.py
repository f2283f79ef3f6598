"""Time as the service handles it: everything is UTC and aware, and RFC 3339 on the wire."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import overload

import numpy as np
import numpy.typing as npt


@overload
def as_utc(value: datetime) -> datetime: ...
@overload
def as_utc(value: None) -> None: ...
@overload
def as_utc(value: datetime | None) -> datetime | None: ...


def as_utc(value: datetime | None) -> datetime | None:
    """Aware UTC datetime; a naive value (no offset given, or from SQLite) is taken as UTC."""
    if value is None:
        return None
    if value.tzinfo is None:
        return value.replace(tzinfo=UTC)
    return value.astimezone(UTC)


def rfc3339(value: datetime | None) -> str | None:
    value = as_utc(value)
    return None if value is None else value.isoformat().replace("+00:00", "Z")


def rfc3339_ms_each(time_s: npt.NDArray[np.float64]) -> list[str]:
    """Unix seconds -> ``YYYY-MM-DDTHH:MM:SS.sssZ`` strings (to the nearest millisecond), vectorised."""
    millis = np.rint(np.asarray(time_s, dtype=np.float64) * 1000.0).astype("int64").astype("datetime64[ms]")
    return np.datetime_as_string(millis, unit="ms", timezone="UTC").tolist()


def rfc3339_ms(time_s: float) -> str:
    """Unix seconds -> ``2026-12-12T14:04:58.500Z``: the REST API's and the live stream's time of a point.

    ``rfc3339_ms_each``'s result for one value (``round`` rounds half to even, as ``np.rint``),
    in plain integer arithmetic: the live stream formats one time per uplink, and a one-element
    numpy conversion costs about 15 times as much."""
    try:
        seconds, millis = divmod(round(time_s * 1000.0), 1000)
        return f"{datetime.fromtimestamp(seconds, UTC):%Y-%m-%dT%H:%M:%S}.{millis:03d}Z"
    except (OverflowError, ValueError, OSError):  # beyond datetime's years 1-9999, or not finite
        return rfc3339_ms_each(np.array([time_s], dtype=np.float64))[0]
