"""GeoJSON Polygon validation and vectorised point-in-polygon with depth, in metres.

A facility is a few kilometres across at most, so each polygon is projected once onto a local
equirectangular plane around its own bounding-box centre (x east, y north, metres, WGS84 radii
of curvature there): within a few kilometres the distance error stays far below GNSS noise.
Inside-ness is the even-odd rule over every ring (the shell and its holes), so a point in a hole
is outside. ``depth_m`` is the signed
distance to the nearest edge of any ring: positive inside, negative outside; the alert engine's
hysteresis compares it with each point's accuracy radius.

Cost: points x edges, both as numpy arrays (an uplink's ~30-300 points against at most
``MAX_VERTICES`` edges); nothing here grows with a badge's history.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from fusion.geodesy import LocalFrame

WGS84_A = 6_378_137.0
WGS84_E2 = 6.69437999014e-3
MAX_RINGS = 32  # the shell and up to 31 holes
MAX_VERTICES = 2_000  # over all rings
MAX_EXTENT_M = 50_000.0  # a facility zone, not a country
MIN_AREA_M2 = 1.0

F64 = npt.NDArray[np.float64]


class GeometryError(ValueError):
    """The geometry is not a polygon we accept; ``str()`` says which rule it broke."""


@dataclass(frozen=True)
class Polygon:
    """A validated polygon in its local plane: edges of every ring as (x0, y0, x1, y1) arrays."""

    lat0: float
    lon0: float
    x0: F64
    y0: F64
    x1: F64
    y1: F64

    def project(self, lat_deg: F64, lon_deg: F64) -> tuple[F64, F64]:
        return _project(lat_deg, lon_deg, self.lat0, self.lon0)

    def geodetic_bounds(self) -> tuple[float, float, float, float]:
        """(lat_min, lat_max, lon_min, lon_max) of every ring's vertices, padded by ~0.1 mm
        against rounding. The local plane is a linear map of (lat, lon), so a point outside these
        bounds is outside the polygon."""
        x = np.concatenate((self.x0, self.x1))
        y = np.concatenate((self.y0, self.y1))
        east_per_deg, north_per_deg = _metres_per_degree(self.lat0)
        pad_deg = 1e-9
        return (self.lat0 + float(y.min()) / north_per_deg - pad_deg,
                self.lat0 + float(y.max()) / north_per_deg + pad_deg,
                self.lon0 + float(x.min()) / east_per_deg - pad_deg,
                self.lon0 + float(x.max()) / east_per_deg + pad_deg)

    def depth_m(self, lat_deg: F64, lon_deg: F64) -> F64:
        """Signed distance of each point to the polygon's boundary: > 0 inside, < 0 outside."""
        px, py = self.project(np.asarray(lat_deg, dtype=np.float64), np.asarray(lon_deg, dtype=np.float64))
        px, py = px[:, None], py[:, None]
        x0, y0, x1, y1 = self.x0[None, :], self.y0[None, :], self.x1[None, :], self.y1[None, :]
        # Even-odd crossings of a ray towards +x.
        straddles = (y0 > py) != (y1 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
        crossings = np.count_nonzero(straddles & (px < x_cross), axis=1)
        inside = (crossings % 2) == 1
        # Distance to every edge (point-segment), minimum over edges.
        dx, dy = x1 - x0, y1 - y0
        length2 = dx * dx + dy * dy
        t = np.clip(((px - x0) * dx + (py - y0) * dy) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
        distance = np.sqrt(np.min((x0 + t * dx - px) ** 2 + (y0 + t * dy - py) ** 2, axis=1))
        return np.where(inside, distance, -distance)


def _metres_per_degree(lat0: float) -> tuple[float, float]:
    """(east, north) metres per degree of longitude / latitude at lat0, from the WGS84 radii of
    curvature there (a sphere would be off by up to 0.7 %, i.e. 0.3 m at 50 m from the centre
    of the zone)."""
    sin2 = math.sin(math.radians(lat0)) ** 2
    w = math.sqrt(1.0 - WGS84_E2 * sin2)
    meridian_m = WGS84_A * (1.0 - WGS84_E2) / w**3
    normal_m = WGS84_A / w
    per_deg = math.radians(1.0)
    return per_deg * normal_m * math.cos(math.radians(lat0)), per_deg * meridian_m


def _project(lat_deg: F64, lon_deg: F64, lat0: float, lon0: float) -> tuple[F64, F64]:
    """Metres east/north of (lat0, lon0) on the local equirectangular plane."""
    east_per_deg, north_per_deg = _metres_per_degree(lat0)
    return (lon_deg - lon0) * east_per_deg, (lat_deg - lat0) * north_per_deg


def _position(value: Any, ring: int, index: int) -> tuple[float, float]:
    where = f"ring {ring} position {index}"
    if not isinstance(value, list | tuple) or not 2 <= len(value) <= 3:
        raise GeometryError(f"{where}: a position is [lon, lat] (optionally [lon, lat, alt])")
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in value):
        raise GeometryError(f"{where}: coordinates must be numbers")
    lon, lat = float(value[0]), float(value[1])
    if not (math.isfinite(lon) and math.isfinite(lat)):
        raise GeometryError(f"{where}: coordinates must be finite")
    if not (-180.0 <= lon <= 180.0):
        raise GeometryError(f"{where}: longitude {lon} outside [-180, 180]")
    if not (-90.0 <= lat <= 90.0):
        raise GeometryError(f"{where}: latitude {lat} outside [-90, 90]")
    return lon, lat


def _signed_area(x: F64, y: F64) -> float:
    return 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


def _segments_cross(
    ax0: F64, ay0: F64, ax1: F64, ay1: F64, bx0: F64, by0: F64, bx1: F64, by1: F64
) -> npt.NDArray[np.bool_]:
    """Pairwise: does segment a_i properly intersect or touch segment b_j? (broadcast arrays)."""

    def orient(px: F64, py: F64, qx: F64, qy: F64, rx: F64, ry: F64) -> F64:
        return np.sign((qx - px) * (ry - py) - (qy - py) * (rx - px))

    o1 = orient(ax0, ay0, ax1, ay1, bx0, by0)
    o2 = orient(ax0, ay0, ax1, ay1, bx1, by1)
    o3 = orient(bx0, by0, bx1, by1, ax0, ay0)
    o4 = orient(bx0, by0, bx1, by1, ax1, ay1)
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)

    def on_segment(px: F64, py: F64, qx: F64, qy: F64, rx: F64, ry: F64, o: F64) -> npt.NDArray[np.bool_]:
        return (o == 0) & (np.minimum(px, qx) <= rx) & (rx <= np.maximum(px, qx)) & \
            (np.minimum(py, qy) <= ry) & (ry <= np.maximum(py, qy))

    touching = (on_segment(ax0, ay0, ax1, ay1, bx0, by0, o1) | on_segment(ax0, ay0, ax1, ay1, bx1, by1, o2)
                | on_segment(bx0, by0, bx1, by1, ax0, ay0, o3) | on_segment(bx0, by0, bx1, by1, ax1, ay1, o4))
    return proper | touching


def parse_polygon(geometry: Any) -> Polygon:
    """Validate a GeoJSON Polygon (RFC 7946 §3.1.6) and compile it; GeometryError says why not.

    Rules: ``type`` "Polygon"; 1 to ``MAX_RINGS`` linear rings, the first the shell, the others
    holes; each ring closed (last position == first) with at least 4 positions and 3 distinct
    ones; finite lon in [-180, 180], lat in [-90, 90]; at most ``MAX_VERTICES`` positions in all
    and ``MAX_EXTENT_M`` across; no ring crosses or touches itself or another ring (except a
    ring's consecutive edges at their shared vertex); every hole lies inside the shell; a
    non-zero area. Ring orientation is not enforced (RFC 7946 says parsers should not reject).
    """
    if not isinstance(geometry, dict):
        raise GeometryError("geometry must be a GeoJSON object")
    if geometry.get("type") != "Polygon":
        raise GeometryError(f"geometry type must be 'Polygon', not {geometry.get('type')!r}")
    rings_in = geometry.get("coordinates")
    if not isinstance(rings_in, list) or not rings_in:
        raise GeometryError("coordinates must be a non-empty list of linear rings")
    if len(rings_in) > MAX_RINGS:
        raise GeometryError(f"at most {MAX_RINGS} rings (the shell and {MAX_RINGS - 1} holes)")
    rings: list[list[tuple[float, float]]] = []
    total = 0
    for r, ring in enumerate(rings_in):
        if not isinstance(ring, list):
            raise GeometryError(f"ring {r} must be a list of positions")
        total += len(ring)
        if total > MAX_VERTICES:
            raise GeometryError(f"at most {MAX_VERTICES} positions over all rings")
        positions = [_position(value, r, i) for i, value in enumerate(ring)]
        if len(positions) < 4:
            raise GeometryError(f"ring {r} has {len(positions)} positions; a linear ring needs at least 4")
        if positions[0] != positions[-1]:
            raise GeometryError(f"ring {r} is not closed: its last position must equal its first")
        if len(set(positions)) < 3:
            raise GeometryError(f"ring {r} needs at least 3 distinct positions")
        rings.append(positions)
    lons = np.array([p[0] for ring in rings for p in ring])
    lats = np.array([p[1] for ring in rings for p in ring])
    lat0 = float((lats.min() + lats.max()) / 2.0)
    lon0 = float((lons.min() + lons.max()) / 2.0)
    if lons.max() - lons.min() > 180.0:
        raise GeometryError("polygon spans more than 180 degrees of longitude (antimeridian not supported)")
    projected = []
    for ring in rings:
        x, y = _project(np.array([p[1] for p in ring]), np.array([p[0] for p in ring]), lat0, lon0)
        projected.append((x, y))
    all_x = np.concatenate([x for x, _ in projected])
    all_y = np.concatenate([y for _, y in projected])
    extent = max(float(all_x.max() - all_x.min()), float(all_y.max() - all_y.min()))
    if extent > MAX_EXTENT_M:
        raise GeometryError(f"polygon is {extent / 1000:.1f} km across; at most {MAX_EXTENT_M / 1000:g} km")
    for r, (x, y) in enumerate(projected):
        if abs(_signed_area(x, y)) < MIN_AREA_M2:
            raise GeometryError(f"ring {r} has no area (its positions are collinear or too close)")
    # Edges with their ring index and position within the ring (to exempt adjacent edges).
    ring_of = np.concatenate([np.full(len(x) - 1, r) for r, (x, _) in enumerate(projected)])
    index_of = np.concatenate([np.arange(len(x) - 1) for x, _ in projected])
    count_of = np.concatenate([np.full(len(x) - 1, len(x) - 1) for x, _ in projected])
    x0 = np.concatenate([x[:-1] for x, _ in projected])
    y0 = np.concatenate([y[:-1] for _, y in projected])
    x1 = np.concatenate([x[1:] for x, _ in projected])
    y1 = np.concatenate([y[1:] for _, y in projected])
    nonzero = (x0 != x1) | (y0 != y1)  # repeated positions are allowed; their zero-length edges dropped
    ring_of, index_of, count_of = ring_of[nonzero], index_of[nonzero], count_of[nonzero]
    x0, y0, x1, y1 = x0[nonzero], y0[nonzero], x1[nonzero], y1[nonzero]
    hits = _segments_cross(x0[:, None], y0[:, None], x1[:, None], y1[:, None],
                           x0[None, :], y0[None, :], x1[None, :], y1[None, :])
    same_ring = ring_of[:, None] == ring_of[None, :]
    gap = np.abs(index_of[:, None] - index_of[None, :])
    adjacent = same_ring & ((gap <= 1) | (gap == count_of[:, None] - 1))
    hits &= ~adjacent
    if hits.any():
        i, j = (int(v) for v in np.argwhere(hits)[0])
        if ring_of[i] == ring_of[j]:
            raise GeometryError(f"ring {int(ring_of[i])} intersects itself (edges {int(index_of[i])} and "
                                f"{int(index_of[j])})")
        raise GeometryError(f"rings {int(ring_of[i])} and {int(ring_of[j])} intersect")
    # Adjacent edges of a ring may still fold back onto each other (a spike): collinear overlap.
    polygon = Polygon(lat0, lon0, x0, y0, x1, y1)
    shell = Polygon(lat0, lon0, *(arr[ring_of == 0] for arr in (x0, y0, x1, y1)))
    for r, ring in enumerate(rings[1:], start=1):
        lon, lat = ring[0]
        if shell.depth_m(np.array([lat]), np.array([lon]))[0] <= 0.0:
            raise GeometryError(f"hole {r} is not inside the shell (ring 0)")
    return polygon


def local_rectangle(frame: LocalFrame, north: tuple[float, float], east: tuple[float, float]) -> dict[str, Any]:
    """A GeoJSON Polygon: the rectangle ``north`` x ``east`` (metres in a facility's local frame),
    counter-clockwise (the demo's zones, and the tests')."""
    ring = []
    for n, e in ((north[0], east[0]), (north[0], east[1]), (north[1], east[1]), (north[1], east[0]),
                 (north[0], east[0])):
        lat, lon = frame.to_geodetic(n, e)
        ring.append([round(float(lon), 8), round(float(lat), 8)])
    return {"type": "Polygon", "coordinates": [ring]}
