"""Strict readers for network-server JSON: every wrong shape becomes a :class:`MessageError`.

Network servers omit empty fields and add new ones at any time, so the adapters read only what
they need, accept absence where the server may omit a field, and reject wrong types with a
message that names the field (the webhook answers it as a 4xx with that reason).
"""

from __future__ import annotations

import base64
import binascii
import math
import re
from datetime import UTC, datetime, timedelta, timezone
from typing import Any, Final

from ingest.messages import MessageError, is_dev_eui

_RFC3339: Final = re.compile(
    r"(?P<date>\d{4}-\d{2}-\d{2})[Tt ](?P<time>\d{2}:\d{2}:\d{2})(?:\.(?P<fraction>\d{1,12}))?"
    r"(?P<zone>[Zz]|[+-]\d{2}:\d{2})"
)


PLAUSIBLE_FROM = datetime(2000, 1, 1, tzinfo=UTC)
PLAUSIBLE_UNTIL = datetime(2200, 1, 1, tzinfo=UTC)


def parse_rfc3339(value: object, field: str) -> datetime:
    """An RFC 3339 timestamp (any number of fraction digits, e.g. TTS's nanoseconds) as an aware
    UTC datetime. Fractions beyond microseconds are truncated, never rounded, so a time never
    moves into the next second."""
    if not isinstance(value, str):
        raise MessageError(f"{field} must be an RFC 3339 string, not {type(value).__name__}")
    match = _RFC3339.fullmatch(value.strip())
    if match is None:
        raise MessageError(f"{field} is not an RFC 3339 timestamp: {value[:64]!r}")
    fraction = (match["fraction"] or "").ljust(6, "0")[:6]
    zone = match["zone"].upper()
    try:
        base = datetime.fromisoformat(f"{match['date']}T{match['time']}")
        if zone == "Z":
            offset = timedelta(0)
        else:
            sign = 1 if zone[0] == "+" else -1
            offset = sign * timedelta(hours=int(zone[1:3]), minutes=int(zone[4:6]))
            if offset >= timedelta(hours=24) or offset <= -timedelta(hours=24):
                raise ValueError("offset out of range")
    except ValueError as error:
        raise MessageError(f"{field} is not a valid time: {value[:64]!r} ({error})") from None
    try:
        parsed = base.replace(microsecond=int(fraction), tzinfo=timezone(offset)).astimezone(UTC)
    except OverflowError:  # e.g. 0001-01-01T00:00:00+01:00 is before datetime.min in UTC
        raise MessageError(f"{field} is out of the representable range: {value[:64]!r}") from None
    if not PLAUSIBLE_FROM <= parsed < PLAUSIBLE_UNTIL:
        # A network server's clock this far off is broken; such a time would also name an absurd
        # day partition of the archive.
        raise MessageError(f"{field} is not a plausible network-server time: {value[:64]!r}")
    return parsed


def decode_base64(value: object, field: str) -> bytes:
    """Standard base64 (both servers use it for payloads), padding required, no stray characters."""
    if not isinstance(value, str):
        raise MessageError(f"{field} must be a base64 string, not {type(value).__name__}")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise MessageError(f"{field} is not valid base64: {value[:64]!r}") from None


def normalise_dev_eui(value: object, field: str) -> str:
    """DevEUIs are case-insensitive hex; the project stores 16 lower-case digits."""
    if not isinstance(value, str):
        raise MessageError(f"{field} must be a string of 16 hex digits, not {type(value).__name__}")
    if not is_dev_eui(value):
        raise MessageError(f"{field} must be 16 hex digits, got {value[:32]!r}")
    return value.lower()


def get_object(container: dict[str, Any], key: str, field: str, *, required: bool) -> dict[str, Any] | None:
    value = container.get(key)
    if value is None:
        if required:
            raise MessageError(f"{field} missing")
        return None
    if not isinstance(value, dict):
        raise MessageError(f"{field} must be an object, not {type(value).__name__}")
    return value


def get_str(container: dict[str, Any], key: str, field: str, *, required: bool = False) -> str | None:
    value = container.get(key)
    if value is None:
        if required:
            raise MessageError(f"{field} missing")
        return None
    if not isinstance(value, str):
        raise MessageError(f"{field} must be a string, not {type(value).__name__}")
    return value


def get_int(
    container: dict[str, Any], key: str, field: str, *, low: int, high: int
) -> int | None:
    """An optional integer in ``[low, high]``. Accepts the decimal strings protobuf JSON uses for
    64-bit values (``"916800000"``) but not floats, booleans or other strings."""
    value = container.get(key)
    if value is None:
        return None
    if isinstance(value, str) and re.fullmatch(r"-?\d{1,20}", value):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"{field} must be an integer, not {type(value).__name__}")
    if not low <= value <= high:
        raise MessageError(f"{field} {value} out of range ({low}..{high})")
    return value


def number_or_none(value: object) -> float | None:
    """Radio metadata are informative: a missing or odd value is dropped, never an error."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:  # an integer beyond the float range
        return None
    return number if math.isfinite(number) else None


def lora_data_rate(lora: object, spreading_factor_key: str) -> dict[str, Any]:
    """``spreading_factor``, ``bandwidth_hz`` and ``data_rate`` ("SF7BW125") of a LoRa modulation
    object; both servers send it, under their own spelling of the spreading-factor key."""
    if not isinstance(lora, dict):
        return {}
    rate: dict[str, Any] = {}
    spreading_factor = number_or_none(lora.get(spreading_factor_key))
    bandwidth_hz = number_or_none(lora.get("bandwidth"))
    if spreading_factor is not None:
        rate["spreading_factor"] = int(spreading_factor)
    if bandwidth_hz is not None:
        rate["bandwidth_hz"] = int(bandwidth_hz)
    if spreading_factor is not None and bandwidth_hz is not None:
        rate["data_rate"] = f"SF{int(spreading_factor)}BW{int(bandwidth_hz) // 1000}"
    return rate


def reception_time(now: datetime | None) -> datetime:
    """The fallback when a message carries no network time: the caller's reception time, in UTC."""
    return now.astimezone(UTC) if now is not None else datetime.now(UTC)
