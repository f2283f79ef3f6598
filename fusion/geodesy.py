"""Geodetic <-> facility-local NED conversion.

Every facility has one origin (``lat0_deg``, ``lon0_deg``, ``alt0_m``); all badges of that
facility are filtered in the same local north-east-down frame, so their tracks share coordinates
and a fix can initialise a filter directly with its NED position (FUSION.md, "facility-wide
origin"). The conversion is pymap3d's ``geodetic2ned``/``ned2geodetic`` on WGS84, which is what
the thesis used. Within a facility (a few km at most) the tangent-plane approximation of the down
axis is irrelevant: ``to_geodetic`` places points on the tangent plane (down = 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt
import pymap3d

FloatOrArray = TypeVar("FloatOrArray", float, npt.NDArray[np.float64])


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """A facility's local NED frame, tangent to the WGS84 ellipsoid at its origin."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat0_deg <= 90.0) or not (-180.0 <= self.lon0_deg <= 180.0):
            raise ValueError(f"origin out of range: lat {self.lat0_deg}, lon {self.lon0_deg}")

    def to_ned(
        self, lat_deg: FloatOrArray, lon_deg: FloatOrArray, alt_m: FloatOrArray | float = 0.0
    ) -> tuple[FloatOrArray, FloatOrArray]:
        """North and east of a geodetic point (scalars or arrays), metres."""
        north_m, east_m, _down_m = pymap3d.geodetic2ned(
            lat_deg, lon_deg, alt_m, self.lat0_deg, self.lon0_deg, self.alt0_m
        )
        if np.ndim(north_m) == 0:
            return float(north_m), float(east_m)  # type: ignore[return-value]
        return np.asarray(north_m, dtype=np.float64), np.asarray(east_m, dtype=np.float64)  # type: ignore[return-value]

    def to_geodetic(
        self, north_m: FloatOrArray, east_m: FloatOrArray
    ) -> tuple[FloatOrArray, FloatOrArray]:
        """Latitude and longitude (degrees) of local points on the tangent plane (down = 0)."""
        north = np.asarray(north_m, dtype=np.float64)
        east = np.asarray(east_m, dtype=np.float64)
        lat_deg, lon_deg, _alt_m = pymap3d.ned2geodetic(
            north, east, np.zeros_like(north), self.lat0_deg, self.lon0_deg, self.alt0_m
        )
        if np.ndim(lat_deg) == 0:
            return float(lat_deg), float(lon_deg)  # type: ignore[return-value]
        return np.asarray(lat_deg, dtype=np.float64), np.asarray(lon_deg, dtype=np.float64)  # type: ignore[return-value]
