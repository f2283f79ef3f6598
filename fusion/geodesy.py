"""Geodetic <-> facility-local NED conversion.

Every facility has one origin (``lat0_deg``, ``lon0_deg``, ``alt0_m``); all badges of that
facility are filtered in the same local north-east-down frame, so their tracks share coordinates
and a fix can initialise a filter directly with its NED position (FUSION.md, "facility-wide
origin"). The conversion is pymap3d's ``geodetic2ned``/``ned2geodetic`` on WGS84, which is what
the thesis used. Within a facility (a few km at most) the tangent-plane approximation of the down
axis is irrelevant: ``to_geodetic`` places points on the tangent plane (down = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt
import pymap3d

FloatOrArray = TypeVar("FloatOrArray", float, npt.NDArray[np.float64])


# WGS84 (as pymap3d's default ellipsoid).
_A_M = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


def _ecef(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    sin_lat = math.sin(lat_rad)
    cos_lat = math.cos(lat_rad)
    prime_vertical_m = _A_M / math.sqrt(1.0 - _E2 * sin_lat * sin_lat)
    return (
        (prime_vertical_m + alt_m) * cos_lat * math.cos(lon_rad),
        (prime_vertical_m + alt_m) * cos_lat * math.sin(lon_rad),
        (prime_vertical_m * (1.0 - _E2) + alt_m) * sin_lat,
    )


@dataclass(frozen=True)
class LocalFrame:
    """A facility's local NED frame, tangent to the WGS84 ellipsoid at its origin."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat0_deg <= 90.0) or not (-180.0 <= self.lon0_deg <= 180.0):
            raise ValueError(f"origin out of range: lat {self.lat0_deg}, lon {self.lon0_deg}")
        lat0 = math.radians(self.lat0_deg)
        lon0 = math.radians(self.lon0_deg)
        # Origin in ECEF and the ECEF -> (north, east) rows of the rotation, for the scalar path.
        object.__setattr__(
            self,
            "_scalar",
            (
                _ecef(lat0, lon0, self.alt0_m),
                (-math.sin(lat0) * math.cos(lon0), -math.sin(lat0) * math.sin(lon0), math.cos(lat0)),
                (-math.sin(lon0), math.cos(lon0), 0.0),
            ),
        )

    def ned_of_fix(self, lat_deg: float, lon_deg: float, alt_m: float = 0.0) -> tuple[float, float]:
        """North and east of one point, in plain float arithmetic (about 1 us, no numpy).

        The filter converts every fix through this one function, whether it processes one uplink
        or a whole fleet, so both paths agree bit for bit. Same formulas as pymap3d's
        geodetic2ecef + uvw2enu; agreement with ``geodetic2ned`` is tested (< 1e-6 m).
        """
        origin, north_row, east_row = self._scalar  # type: ignore[attr-defined]
        x, y, z = _ecef(math.radians(lat_deg), math.radians(lon_deg), alt_m)
        dx = x - origin[0]
        dy = y - origin[1]
        dz = z - origin[2]
        return (
            north_row[0] * dx + north_row[1] * dy + north_row[2] * dz,
            east_row[0] * dx + east_row[1] * dy,
        )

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
