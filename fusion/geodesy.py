"""Geodetic <-> facility-local NED conversion.

Every facility has one origin (``lat0_deg``, ``lon0_deg``, ``alt0_m``); all badges of that
facility are filtered in the same local north-east-down frame, so their tracks share coordinates
and a fix can initialise a filter directly with its NED position (FUSION.md, "facility-wide
origin"). The conversion is pymap3d's ``geodetic2ned``/``ned2geodetic`` on WGS84, which is what
the thesis used. Within a facility (a few km at most) the tangent-plane approximation of the down
axis is irrelevant: ``to_geodetic`` places points on the tangent plane (down = 0).

Every stored track point goes through ``to_geodetic`` (about 2 points a second per walking badge),
so it runs pymap3d's formulas compiled (``_ned_to_geodetic``) rather than pymap3d itself, whose
dozens of small numpy operations per call were the largest single cost of ingesting an uplink;
agreement with pymap3d is tested (< 1e-9 degrees).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt
import pymap3d
from numba import njit

FloatOrArray = TypeVar("FloatOrArray", float, npt.NDArray[np.float64])


# WGS84 (as pymap3d's default ellipsoid).
_A_M = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)
_B_M = _A_M * (1.0 - _F)  # semi-minor axis
_HALF_PI_LESS_EPS = math.pi / 2 - float(np.finfo(np.float64).eps)


def _ecef(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    sin_lat = math.sin(lat_rad)
    cos_lat = math.cos(lat_rad)
    prime_vertical_m = _A_M / math.sqrt(1.0 - _E2 * sin_lat * sin_lat)
    return (
        (prime_vertical_m + alt_m) * cos_lat * math.cos(lon_rad),
        (prime_vertical_m + alt_m) * cos_lat * math.sin(lon_rad),
        (prime_vertical_m * (1.0 - _E2) + alt_m) * sin_lat,
    )


@njit(cache=True)
def _ned_to_geodetic(
    north_m: npt.NDArray[np.float64], east_m: npt.NDArray[np.float64], lat0_rad: float, lon0_rad: float,
    alt0_m: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Latitude and longitude (degrees) of tangent-plane points (down = 0): pymap3d's
    ``ned2geodetic`` = ``enu2ecef`` (origin + ``enu2uvw``) then ``ecef2geodetic``, the latter after
    You, R.-J. (2000), "Transformation of Cartesian to Geodetic Coordinates without Iterations",
    J. Surveying Eng. 126(1), eqns. 4a-4c, 7 and 13, in the same order of operations."""
    sin_lat0, cos_lat0 = math.sin(lat0_rad), math.cos(lat0_rad)
    sin_lon0, cos_lon0 = math.sin(lon0_rad), math.cos(lon0_rad)
    prime_vertical_m = _A_M**2 / math.hypot(_A_M * cos_lat0, _B_M * sin_lat0)
    x0 = (prime_vertical_m + alt0_m) * cos_lat0 * cos_lon0
    y0 = (prime_vertical_m + alt0_m) * cos_lat0 * sin_lon0
    z0 = (prime_vertical_m * (_B_M / _A_M) ** 2 + alt0_m) * sin_lat0
    linear_eccentricity_m = math.sqrt(_A_M**2 - _B_M**2)  # E of You (2000)
    e2_m2 = linear_eccentricity_m**2
    lat_deg = np.empty_like(north_m)
    lon_deg = np.empty_like(north_m)
    for i in range(north_m.size):
        # enu2uvw with up = 0, then the origin's ECEF added
        t = -sin_lat0 * north_m[i]
        x = x0 + (cos_lon0 * t - sin_lon0 * east_m[i])
        y = y0 + (sin_lon0 * t + cos_lon0 * east_m[i])
        z = z0 + cos_lat0 * north_m[i]
        r2 = x**2 + y**2 + z**2
        u = math.sqrt(0.5 * (r2 - e2_m2) + 0.5 * math.hypot(r2 - e2_m2, 2 * linear_eccentricity_m * z))  # 4a
        hxy = math.hypot(x, y)
        hue = math.hypot(u, linear_eccentricity_m)
        if abs(u) <= 1e-8 or abs(hxy) <= 1e-8:  # on the polar axis (pymap3d: isclose(., 0))
            beta = 0.0 if abs(z) <= 1e-8 else (math.pi / 2 if z > 0 else -math.pi / 2)
        else:
            beta = math.atan(hue / u * z / hxy)  # 4b
            beta += ((_B_M * u - _A_M * hue + e2_m2) * math.sin(beta)) / (
                _A_M * hue * 1 / math.cos(beta) - e2_m2 * math.cos(beta))  # 13
        if abs(beta) >= _HALF_PI_LESS_EPS:  # pymap3d's patch for the poles
            lat_deg[i] = math.copysign(90.0, beta)
        else:
            lat_deg[i] = math.degrees(math.atan(_A_M / _B_M * math.tan(beta)))  # 4c
        lon_deg[i] = math.degrees(math.atan2(y, x))
    return lat_deg, lon_deg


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
        if north.shape != east.shape:
            raise ValueError(f"north and east differ in shape: {north.shape} and {east.shape}")
        lat_deg, lon_deg = _ned_to_geodetic(
            np.ascontiguousarray(north.reshape(-1)), np.ascontiguousarray(east.reshape(-1)),
            math.radians(self.lat0_deg), math.radians(self.lon0_deg), self.alt0_m,
        )
        if north.ndim == 0:
            return float(lat_deg[0]), float(lon_deg[0])  # type: ignore[return-value]
        return lat_deg.reshape(north.shape), lon_deg.reshape(north.shape)  # type: ignore[return-value]
