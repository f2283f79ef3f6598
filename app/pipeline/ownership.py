"""Device ownership: which facility a network-server message claims its device for, and when
that contradicts the badge already stored under its DevEUI.

A DevEUI alone does not identify a device across tenants: anyone holding an ingest key can
present any DevEUI, first. So a message of an existing badge claims the device for a facility:

1. its application's mapped facility (``facility_applications``, then ``BADGETRACK_APPLICATIONS``):
   the configured mapping wins over whoever was first seen with the DevEUI;
2. else the facility of the ingest key that delivered it (an ingest key of a facility);
3. else (a deployment ingest key or MQTT, unmapped application): the badge's own facility when
   the message names the badge's application (or none), the default facility when it names
   another one.

A claim for another facility than the badge's is a conflict (:class:`DeviceConflict`): the raw
message is archived in the claiming facility, processed into nothing, and answered 409 for an
operator to resolve; it is never merged into the other tenant's badge. Whether the key may
deliver to the claimed facility at all is the pipeline's key-scope check (403).
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy.orm import Session

from app.pipeline.facilities import ensure_default_facility, get_or_create_facility
from app.settings import Settings


@dataclass(frozen=True, slots=True)
class StoredDevice:
    """What the badge row says about the device: its facility and the application it came from."""

    facility_id: int
    facility_name: str
    application_id: str | None


@dataclass(frozen=True, slots=True)
class DeviceConflict:
    """The DevEUI is a badge of another facility than ``claimed_facility_id``."""

    dev_eui: str
    application_id: str | None
    claimed_facility_id: int

    @property
    def reason(self) -> str:
        """Said to the claiming side: which device and application, not whose badge it is."""
        return (f"DevEUI {self.dev_eui} is a badge of another facility; this message of application "
                f"{self.application_id!r} is archived as a conflict for an operator to resolve")


def claimed_facility_id(
    session: Session,
    settings: Settings,
    device: StoredDevice,
    *,
    application_id: str | None,
    mapped_facility_id: int | None,
    key_facility_id: int | None,
) -> int:
    """The facility the message claims ``device`` for (module docstring). ``mapped_facility_id`` is
    the ``facility_applications`` row of ``application_id``, read by the caller with its badge lock.

    Queries only where a claim leaves the badge's facility (or names a facility of
    ``BADGETRACK_APPLICATIONS`` other than the badge's), so the in-order path costs nothing more.
    """
    if mapped_facility_id is not None:
        return mapped_facility_id
    mapped_name = settings.applications.get(application_id) if application_id else None
    if mapped_name is not None:
        if mapped_name == device.facility_name:
            return device.facility_id
        return get_or_create_facility(session, mapped_name, settings).id
    if key_facility_id is not None:
        return key_facility_id
    if application_id is None or application_id == device.application_id:
        return device.facility_id
    return ensure_default_facility(session, settings).id
