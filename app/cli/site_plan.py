"""The demo facility's site plan, drawn here (no image file, no drawing library): the aisle grid
the simulated fleet walks (fusion.simulator.fleet_scenario: 20 m aisles within +-150 m), the
buildings between them, the tank farm, the perimeter fence and the muster point, rasterised
north up and encoded as a PNG with zlib alone.

The image covers ``HALF_SIZE_M`` metres each way about the facility origin; ``corners`` gives
its south-west and north-east corners for ``PUT /facilities/{id}/site-plan``.
"""

from __future__ import annotations

import struct
import zlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fusion.geodesy import LocalFrame

HALF_SIZE_M = 180.0
METRES_PER_PX = 0.5
SIZE_PX = int(2 * HALF_SIZE_M / METRES_PER_PX)

Colour = tuple[int, int, int]
GROUND: Colour = (236, 232, 220)
ROAD: Colour = (200, 200, 196)
BUILDING: Colour = (188, 178, 160)
ROOF_EDGE: Colour = (150, 140, 122)
TANK: Colour = (170, 180, 190)
FENCE: Colour = (120, 120, 120)
ASSEMBLY: Colour = (170, 215, 195)
ASSEMBLY_MARK: Colour = (15, 118, 110)

AISLES_M = tuple(-150.0 + 20.0 * i for i in range(16))  # fleet_scenario's grid
ROAD_HALF_WIDTH_M = 2.5
TANK_FARM_M = ((30.0, 90.0), (30.0, 90.0))  # (north, east) ranges, as the demo's restricted zone
PERIMETER_M = 135.0  # the demo's permitted area is +-135 m
MUSTER_M = ((-130.0, -90.0), (-130.0, -90.0))  # the demo's muster zone


class Canvas:
    """An RGB raster addressed in local metres (north up)."""

    def __init__(self, background: Colour) -> None:
        self.rows = [bytearray(bytes(background) * SIZE_PX) for _ in range(SIZE_PX)]

    @staticmethod
    def _px(east_m: float) -> int:
        return int(round((east_m + HALF_SIZE_M) / METRES_PER_PX))

    @staticmethod
    def _row(north_m: float) -> int:
        return int(round((HALF_SIZE_M - north_m) / METRES_PER_PX))

    def rectangle(self, north: tuple[float, float], east: tuple[float, float], colour: Colour) -> None:
        top, bottom = max(0, self._row(north[1])), min(SIZE_PX, self._row(north[0]))
        left, right = max(0, self._px(east[0])), min(SIZE_PX, self._px(east[1]))
        if right <= left:
            return
        span = bytes(colour) * (right - left)
        for row in self.rows[top:bottom]:
            row[3 * left:3 * right] = span

    def disc(self, centre_north_m: float, centre_east_m: float, radius_m: float, colour: Colour) -> None:
        steps = int(radius_m / METRES_PER_PX)
        for k in range(-steps, steps + 1):
            dn = k * METRES_PER_PX
            half = (radius_m ** 2 - dn ** 2) ** 0.5
            self.rectangle((centre_north_m + dn, centre_north_m + dn + METRES_PER_PX),
                           (centre_east_m - half, centre_east_m + half), colour)

    def outline(self, north: tuple[float, float], east: tuple[float, float], width_m: float, colour: Colour) -> None:
        (s, n), (w, e) = north, east
        self.rectangle((s, s + width_m), (w, e), colour)
        self.rectangle((n - width_m, n), (w, e), colour)
        self.rectangle((s, n), (w, w + width_m), colour)
        self.rectangle((s, n), (e - width_m, e), colour)

    def png(self) -> bytes:
        raw = b"".join(b"\x00" + bytes(row) for row in self.rows)  # filter type 0 per scanline

        def chunk(kind: bytes, data: bytes) -> bytes:
            return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

        header = struct.pack(">IIBBBBB", SIZE_PX, SIZE_PX, 8, 2, 0, 0, 0)  # 8-bit RGB
        pixels = zlib.compress(raw, 9)
        return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", pixels) + chunk(b"IEND", b"")


def site_plan_png() -> bytes:
    canvas = Canvas(GROUND)
    # Buildings fill the blocks between aisles, except the yards: tank farm and muster point.
    for south, north in zip(AISLES_M, AISLES_M[1:], strict=False):
        for west, east in zip(AISLES_M, AISLES_M[1:], strict=False):
            block = ((south + ROAD_HALF_WIDTH_M + 1, north - ROAD_HALF_WIDTH_M - 1),
                     (west + ROAD_HALF_WIDTH_M + 1, east - ROAD_HALF_WIDTH_M - 1))
            if _overlaps(block, TANK_FARM_M) or _overlaps(block, MUSTER_M):
                continue
            canvas.rectangle(*block, ROOF_EDGE)
            canvas.rectangle((block[0][0] + 1, block[0][1] - 1), (block[1][0] + 1, block[1][1] - 1), BUILDING)
    for aisle in AISLES_M:
        canvas.rectangle((aisle - ROAD_HALF_WIDTH_M, aisle + ROAD_HALF_WIDTH_M), (-HALF_SIZE_M, HALF_SIZE_M), ROAD)
        canvas.rectangle((-HALF_SIZE_M, HALF_SIZE_M), (aisle - ROAD_HALF_WIDTH_M, aisle + ROAD_HALF_WIDTH_M), ROAD)
    (tank_s, tank_n), (tank_w, tank_e) = TANK_FARM_M
    for north in range(int(tank_s) + 10, int(tank_n), 20):
        for east in range(int(tank_w) + 10, int(tank_e), 20):
            canvas.disc(float(north), float(east), 7.0, FENCE)
            canvas.disc(float(north), float(east), 6.0, TANK)
    canvas.outline((-PERIMETER_M, PERIMETER_M), (-PERIMETER_M, PERIMETER_M), 0.8, FENCE)
    canvas.rectangle(*MUSTER_M, ASSEMBLY)
    canvas.outline(*MUSTER_M, 1.0, ASSEMBLY_MARK)
    # The assembly-point sign: four arrows' worth of bars pointing at a centre square.
    (s, n), (w, e) = MUSTER_M
    cn, ce = (s + n) / 2, (w + e) / 2
    canvas.rectangle((cn - 3, cn + 3), (ce - 3, ce + 3), ASSEMBLY_MARK)
    for d in (-1, 1):
        canvas.rectangle((cn + d * 12 - 1, cn + d * 12 + 1), (ce - 8, ce + 8), ASSEMBLY_MARK)
        canvas.rectangle((cn - 8, cn + 8), (ce + d * 12 - 1, ce + d * 12 + 1), ASSEMBLY_MARK)
    # North arrow in the north-east corner.
    for k in range(12):
        canvas.rectangle((160.0 - k, 161.0 - k), (170.0 - k / 2, 170.0 + k / 2), (60, 60, 60))
    return canvas.png()


def _overlaps(a: tuple[tuple[float, float], tuple[float, float]],
              b: tuple[tuple[float, float], tuple[float, float]]) -> bool:
    return all(a[i][0] < b[i][1] and b[i][0] < a[i][1] for i in (0, 1))


def corners(frame: LocalFrame) -> dict[str, float]:
    """South, west, north and east (degrees) of the image's edges about ``frame``'s origin."""
    south, west = frame.to_geodetic(-HALF_SIZE_M, -HALF_SIZE_M)
    north, east = frame.to_geodetic(HALF_SIZE_M, HALF_SIZE_M)
    return {"south": float(south), "west": float(west), "north": float(north), "east": float(east)}
