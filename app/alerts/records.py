"""Alert rows: their one JSON shape (``GET /api/v1/alerts`` items, live ``alert`` messages) and
their insertion.

Every alert is inserted in the transaction that decided it (the ingest of an uplink, a tick of
the offline checker), so it commits or rolls back with its cause: never lost, never doubled.
What must happen after the commit (live stream, downlink to the wearer) travels with it as a
:class:`RaisedAlert`.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any, cast

from pydantic import BaseModel, Field
from sqlalchemy import Connection, Table, insert

from app.common.time import as_utc
from app.db.models import Alert
from ingest.codec import AlertCode

GEOFENCE_ENTER = "geofence_enter"
GEOFENCE_EXIT = "geofence_exit"
PANIC = "panic"
LOW_BATTERY = "low_battery"
OFFLINE = "offline"
BACK_ONLINE = "back_online"
NO_MOTION = "no_motion"
ALERT_TYPES = (GEOFENCE_ENTER, GEOFENCE_EXIT, PANIC, LOW_BATTERY, OFFLINE, BACK_ONLINE, NO_MOTION)

_ALERTS = cast(Table, Alert.__table__)


class AlertOut(BaseModel):
    """One alert, as ``GET /api/v1/alerts`` lists it (the live message: :func:`live_body`)."""

    id: int = Field(description="increasing in the order alerts were raised", examples=[412])
    type: str = Field(description=" | ".join(ALERT_TYPES), examples=[GEOFENCE_ENTER])
    badge: str = Field(description="DevEUI, lower-case hex", examples=["70b3d57ed0001a2b"])
    facility_id: int = Field(examples=[1])
    geofence: int | None = Field(default=None, description="geofence id (geofence alerts), else null",
                                 examples=[3])
    time: datetime = Field(description="when it happened (badge time)")
    created_at: datetime = Field(description="when it was raised (server time)")
    details: dict[str, Any] | None = Field(
        default=None,
        description="per type: geofence name/kind, alarm flag and the crossing point; panic's latest position; "
                    "battery percentage; last uplink time",
    )
    acknowledged_at: datetime | None = Field(
        default=None, description="when someone took charge of it (POST /alerts/{id}/ack); null until then")
    acknowledged_by: int | None = Field(default=None, description="the API key id that acknowledged it")

    @classmethod
    def of_row(cls, alert: Alert, dev_eui: str) -> AlertOut:
        """From a stored row and its badge's DevEUI (the list, the acknowledgement, webhooks)."""
        return cls(id=alert.id, type=alert.type, badge=dev_eui, facility_id=alert.facility_id,
                   geofence=alert.geofence_id, time=alert.time, created_at=alert.created_at,
                   details=alert.details, acknowledged_at=alert.acknowledged_at,
                   acknowledged_by=alert.acknowledged_key_id)


@dataclass(frozen=True, slots=True)
class RaisedAlert:
    """An alert committed (or about to be) with what the after-commit dispatch needs."""

    alert: AlertOut
    badge_id: int
    downlink_code: AlertCode | None = None  # command 0x04 code to send to the wearer, if any


def insert_alert(
    connection: Connection, *, facility_id: int, badge_id: int, dev_eui: str, type_: str, time: datetime,
    created_at: datetime, geofence_id: int | None = None, details: dict[str, Any] | None = None,
    downlink_code: AlertCode | None = None,
) -> RaisedAlert:
    """Insert one alert row (in the caller's transaction) and return it as raised."""
    alert_id = connection.execute(
        insert(_ALERTS).returning(_ALERTS.c.id),
        {"facility_id": facility_id, "badge_id": badge_id, "type": type_, "geofence_id": geofence_id,
         "time": time, "created_at": created_at, "details": details},
    ).scalar_one()
    out = AlertOut(id=int(alert_id), type=type_, badge=dev_eui, facility_id=facility_id, geofence=geofence_id,
                   time=time, created_at=created_at, details=details)
    return RaisedAlert(out, badge_id, downlink_code)


def position_details(time: datetime | None, lat: float | None, lon: float | None,
                     accuracy_m: float | None) -> dict[str, Any]:
    """A badge's stored newest position as alert ``details`` fields (all null without one): where
    to look for the wearer of a panic, a stillness, a silence."""
    if time is None:
        return {"time": None, "lat": None, "lon": None, "accuracy_m": None}
    return {"time": as_utc(time).isoformat(), "lat": lat, "lon": lon,
            "accuracy_m": round(accuracy_m, 2) if accuracy_m is not None else None}


def live_body(alert: AlertOut) -> dict[str, Any]:
    """The live stream's ``alert`` message fields: those of ``GET /alerts``, JSON-encoded the same
    way, except that the message's own ``type`` is ``"alert"`` (CONTRACT), so the alert's type
    travels as ``alert_type``."""
    body = alert.model_dump(mode="json")
    body["alert_type"] = body.pop("type")
    return body
