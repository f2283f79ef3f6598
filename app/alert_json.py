"""One JSON shape for an alert, wherever it leaves the server: ``GET /api/v1/alerts`` items, live
``{"type": "alert", ...}`` messages and webhook delivery bodies (CONTRACT.md: "same fields as
GET /alerts").

``{"id", "type", "badge" (DevEUI), "facility_id", "geofence" (id or null), "time" (badge time),
"created_at", "details" (object or null)}`` -- the fields of the alert engine's ``AlertOut``
(app/alerts/records.py), times RFC 3339 UTC with ``Z`` as pydantic writes them elsewhere
in the API. Kept out of any route or engine module so that the alert engine, the alerts route
and the webhook worker import it without importing each other.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import Select, select

from app.db.models import Alert, Badge

# The alert types raised today: CONTRACT.md's list (it ends with "…": new types may come) and
# back_online, which the alert engine (app/alerts/records.py) raises when an offline badge returns.
ALERT_TYPES: tuple[str, ...] = ("geofence_enter", "geofence_exit", "panic", "low_battery", "offline", "back_online")


def rfc3339(value: datetime) -> str:
    """UTC, ``Z`` suffix, microseconds only when present (pydantic's own datetime output)."""
    if value.tzinfo is None:
        value = value.replace(tzinfo=UTC)
    return value.astimezone(UTC).isoformat().replace("+00:00", "Z")


def alert_json(alert: Alert, dev_eui: str) -> dict[str, Any]:
    """The alert as its JSON object; ``dev_eui`` is its badge's (``alerts_with_badge`` joins it)."""
    return {
        "id": alert.id,
        "type": alert.type,
        "badge": dev_eui,
        "facility_id": alert.facility_id,
        "geofence": alert.geofence_id,
        "time": rfc3339(alert.time),
        "created_at": rfc3339(alert.created_at),
        "details": alert.details,
    }


def alerts_with_badge() -> Select[tuple[Alert, str]]:
    """``SELECT alert, badge.dev_eui`` to filter and order further; rows feed :func:`alert_json`."""
    return select(Alert, Badge.dev_eui).join(Badge, Badge.id == Alert.badge_id)
