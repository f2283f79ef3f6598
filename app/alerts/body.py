"""The JSON body of an alert as webhooks deliver it: exactly an item of ``GET /api/v1/alerts``.

The one shape is the alert engine's :class:`app.alerts.records.AlertOut` (``id``, ``type``,
``badge`` DevEUI, ``facility_id``, ``geofence`` id or null, ``time`` badge time, ``created_at``,
``details``), JSON-encoded by pydantic as the route encodes it; this module only builds it from
a row of the ``alerts`` table, which is what the webhook worker reads (it never calls the engine).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Select, select

from app.alerts.records import ALERT_TYPES, AlertOut
from app.db.models import Alert, Badge

__all__ = ["ALERT_TYPES", "alert_json", "alerts_with_badge"]


def alert_json(alert: Alert, dev_eui: str) -> dict[str, Any]:
    """The alert as its JSON object; ``dev_eui`` is its badge's (``alerts_with_badge`` joins it)."""
    return AlertOut.of_row(alert, dev_eui).model_dump(mode="json")


def alerts_with_badge() -> Select[Alert, str]:
    """``SELECT alert, badge.dev_eui`` to filter and order further; rows feed :func:`alert_json`."""
    return select(Alert, Badge.dev_eui).join(Badge, Badge.id == Alert.badge_id)
