"""The geofences of a facility, compiled for the ingest and cached per process by version.

Every geofence write bumps ``facilities.geofence_version`` in its own transaction, and the
ingest reads that version together with the badge lock (no extra round trip). The cache reloads
a facility's fences (one query, polygons compiled once) only when the version it read is newer
than the cached one, so an uplink's geofence cost is the new points against the compiled fences,
independent of how many uplinks came before. A facility that never had a fence (version 0)
costs nothing at all.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from sqlalchemy import Connection, select

from app.alerts.geometry import GeometryError, Polygon, parse_polygon
from app.db.models import Geofence

log = logging.getLogger(__name__)

RESTRICTED = "restricted"
PERMITTED = "permitted"
KINDS = (RESTRICTED, PERMITTED)


@dataclass(frozen=True, slots=True)
class Fence:
    id: int
    name: str
    kind: str  # restricted | permitted
    polygon: Polygon


@dataclass(frozen=True)
class FenceSet:
    """A facility's compiled fences and their geodetic bounds, one row per fence."""

    fences: tuple[Fence, ...]
    bounds: npt.NDArray[np.float64]  # (fences, 4): lat_min, lat_max, lon_min, lon_max

    @classmethod
    def of(cls, fences: tuple[Fence, ...]) -> FenceSet:
        bounds = np.array([fence.polygon.geodetic_bounds() for fence in fences], dtype=np.float64)
        return cls(fences, bounds.reshape(len(fences), 4))

    def any_in_bounds(
        self, lat_deg: npt.NDArray[np.float64], lon_deg: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.bool_]:
        """Per fence: does any point lie within its bounds? A point outside them is outside the
        fence, so for the others no point can be inside (one broadcast over points x fences,
        instead of points x edges per fence)."""
        lat, lon = np.asarray(lat_deg)[:, None], np.asarray(lon_deg)[:, None]
        b = self.bounds
        within = (lat >= b[:, 0]) & (lat <= b[:, 1]) & (lon >= b[:, 2]) & (lon <= b[:, 3])
        return np.any(within, axis=0)


NO_FENCES = FenceSet.of(())


class FenceCache:
    """facility id -> (version, fences); thread-safe (ingest runs on many threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._entries: dict[int, tuple[int, FenceSet]] = {}

    def fences(self, connection: Connection, facility_id: int, version: int) -> FenceSet:
        if version <= 0:
            return NO_FENCES
        with self._lock:
            cached = self._entries.get(facility_id)
        # A version older than the cached one was read through a stale join (see the pipeline's
        # lock query); the cached fences are at least as new, and correct.
        if cached is not None and cached[0] >= version:
            return cached[1]
        rows = connection.execute(
            select(Geofence.id, Geofence.name, Geofence.kind, Geofence.geometry)
            # Muster zones raise no alert: they are read by the evacuation board (app/evacuations).
            .where(Geofence.facility_id == facility_id, Geofence.kind.in_(KINDS)).order_by(Geofence.id)
        ).all()
        fences = []
        for fence_id, name, kind, geometry in rows:
            try:
                fences.append(Fence(fence_id, name, kind, parse_polygon(geometry)))
            except GeometryError as exc:  # validated on write; only a hand-edited row gets here
                log.error("stored geofence is invalid; ignored", extra={"geofence_id": fence_id, "error": str(exc)})
        loaded = FenceSet.of(tuple(fences))
        with self._lock:
            current = self._entries.get(facility_id)
            if current is None or current[0] < version:
                self._entries[facility_id] = (version, loaded)
        return loaded
