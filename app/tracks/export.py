"""Streaming track exports: GeoJSON, GPX 1.1 and CSV, written chunk by chunk.

Input is an iterator of track arrays (``time_s``, ``lat_deg``, ``lon_deg``, ``heading_deg``,
``accuracy_m``: equal-length numpy arrays, as ``iter_track`` yields them, one stored
chunk at a time). Output is an iterator of ``bytes`` for a ``StreamingResponse``: memory stays
bounded by one output buffer whatever the range, and the first bytes leave before the last chunk
is read.

Speed: a 24-hour track is ~170,000 points. Building a dict per point and calling ``json.dumps``
costs several microseconds per point; here each column is turned into Python floats once
(``tolist``), times are formatted by numpy in one vectorised call, and one ``%`` template over a
whole chunk renders all its points (one format call per chunk, not per point).

Precision on the wire: 7 decimals of a degree (~1 cm), accuracy 0.01 m, heading 0.01 degree,
time to the millisecond (step times are fractions of a second).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from typing import Any, Protocol
from xml.sax.saxutils import escape

import numpy as np
import numpy.typing as npt

from app.common.time import rfc3339_ms_each

# Output is gathered into pieces of about this size before being handed to the server: large
# enough that per-write overhead vanishes, small enough to stream.
FLUSH_BYTES = 256 * 1024

# A time gap longer than this between consecutive points starts a new GPX <trkseg>, so that map
# tools do not draw a straight line across a lost stretch.
GPX_SEGMENT_GAP_S = 300.0

GPX_EXTENSION_NS = "https://badgetrack.dev/xmlschemas/track/1"

MEDIA_TYPES = {"geojson": "application/geo+json", "gpx": "application/gpx+xml", "csv": "text/csv; charset=utf-8"}
FILE_SUFFIXES = {"geojson": "geojson", "gpx": "gpx", "csv": "csv"}


class TrackColumns(Protocol):
    """What the writers read: equal-length arrays (``app.tracks.chunks.TrackArrays`` is one)."""

    @property
    def time_s(self) -> npt.NDArray[np.float64]: ...
    @property
    def lat_deg(self) -> npt.NDArray[np.float64]: ...
    @property
    def lon_deg(self) -> npt.NDArray[np.float64]: ...
    @property
    def heading_deg(self) -> npt.NDArray[Any]: ...
    @property
    def accuracy_m(self) -> npt.NDArray[Any]: ...


def headings_deg(heading_deg: npt.NDArray[np.floating]) -> list[float]:
    """Headings rounded to the wire's 0.01 degree and kept in [0, 360): 359.996 becomes 0.00,
    not "360.00"."""
    rounded = np.round(np.asarray(heading_deg, dtype=np.float64), 2)
    return np.where(rounded >= 360.0, rounded - 360.0, rounded).tolist()


def _all_finite(*columns: npt.NDArray[np.floating]) -> bool:
    return all(bool(np.isfinite(column).all()) for column in columns)


def _json_number(value: float, digits: int) -> str:
    return "null" if not math.isfinite(value) else f"{value:.{digits}f}"


_GEOJSON_FEATURE = (
    '{"type":"Feature","geometry":{"type":"Point","coordinates":[%.7f,%.7f]},'
    '"properties":{"time":"%s","accuracy_m":%.2f,"heading_deg":%.2f}}'
)


def _geojson_features(chunk: TrackColumns) -> str:
    """All of a chunk's features, comma-separated (no leading or trailing comma)."""
    n = len(chunk.time_s)
    if n == 0:
        return ""
    times = rfc3339_ms_each(chunk.time_s)
    if _all_finite(chunk.lat_deg, chunk.lon_deg, chunk.accuracy_m, chunk.heading_deg):
        rows: npt.NDArray[np.object_] = np.empty((n, 5), dtype=object)
        rows[:, 0] = chunk.lon_deg.tolist()
        rows[:, 1] = chunk.lat_deg.tolist()
        rows[:, 2] = times
        rows[:, 3] = chunk.accuracy_m.astype(np.float64).tolist()
        rows[:, 4] = headings_deg(chunk.heading_deg)
        return ",".join([_GEOJSON_FEATURE] * n) % tuple(rows.ravel().tolist())
    # Rare path: a point without heading or accuracy (null) or without a position (skipped).
    parts = []
    for lon, lat, time, accuracy, heading in zip(
        chunk.lon_deg.tolist(), chunk.lat_deg.tolist(), times, chunk.accuracy_m.tolist(),
        headings_deg(chunk.heading_deg), strict=True,
    ):
        if not (math.isfinite(lat) and math.isfinite(lon)):
            continue
        # %-format like _GEOJSON_FEATURE: the JSON braces would all need doubling in an f-string.
        parts.append(
            '{"type":"Feature","geometry":{"type":"Point","coordinates":[%.7f,%.7f]},'  # noqa: UP031
            '"properties":{"time":"%s","accuracy_m":%s,"heading_deg":%s}}'
            % (lon, lat, time, _json_number(accuracy, 2), _json_number(heading, 2))
        )
    return ",".join(parts)


class _Buffer:
    """Collects text pieces and releases them as bytes once ``FLUSH_BYTES`` is reached."""

    def __init__(self) -> None:
        self._parts: list[str] = []
        self._size = 0

    def add(self, text: str) -> bytes | None:
        if text:
            self._parts.append(text)
            self._size += len(text)
        if self._size >= FLUSH_BYTES:
            return self.take()
        return None

    def take(self) -> bytes:
        data = "".join(self._parts).encode("utf-8")
        self._parts.clear()
        self._size = 0
        return data


def geojson_stream(chunks: Iterable[TrackColumns], *, header: str) -> Iterator[bytes]:
    """A FeatureCollection; ``header`` is the JSON of its foreign members, e.g. ``"badge":"…",``."""
    buffer = _Buffer()
    buffer.add('{"type":"FeatureCollection",' + header + '"features":[')
    first = True
    for chunk in chunks:
        features = _geojson_features(chunk)
        if not features:
            continue
        out = buffer.add(features if first else "," + features)
        first = False
        if out:
            yield out
    buffer.add("]}\n")
    yield buffer.take()


_CSV_ROW = "%s,%.7f,%.7f,%.2f,%.2f\n"


def csv_stream(chunks: Iterable[TrackColumns]) -> Iterator[bytes]:
    """``time,lat,lon,accuracy_m,heading_deg`` with a header row; empty cells for missing values."""
    buffer = _Buffer()
    buffer.add("time,lat,lon,accuracy_m,heading_deg\n")
    for chunk in chunks:
        n = len(chunk.time_s)
        if n == 0:
            continue
        times = rfc3339_ms_each(chunk.time_s)
        if _all_finite(chunk.lat_deg, chunk.lon_deg, chunk.accuracy_m, chunk.heading_deg):
            rows: npt.NDArray[np.object_] = np.empty((n, 5), dtype=object)
            rows[:, 0] = times
            rows[:, 1] = chunk.lat_deg.tolist()
            rows[:, 2] = chunk.lon_deg.tolist()
            rows[:, 3] = chunk.accuracy_m.astype(np.float64).tolist()
            rows[:, 4] = headings_deg(chunk.heading_deg)
            text = (_CSV_ROW * n) % tuple(rows.ravel().tolist())
        else:
            lines = []
            for time, lat, lon, accuracy, heading in zip(
                times, chunk.lat_deg.tolist(), chunk.lon_deg.tolist(), chunk.accuracy_m.tolist(),
                headings_deg(chunk.heading_deg), strict=True,
            ):
                if not (math.isfinite(lat) and math.isfinite(lon)):
                    continue
                acc = f"{accuracy:.2f}" if math.isfinite(accuracy) else ""
                hdg = f"{heading:.2f}" if math.isfinite(heading) else ""
                lines.append(f"{time},{lat:.7f},{lon:.7f},{acc},{hdg}\n")
            text = "".join(lines)
        out = buffer.add(text)
        if out:
            yield out
    yield buffer.take()


_GPX_POINT = (
    '<trkpt lat="%.7f" lon="%.7f"><time>%s</time><extensions>'
    "<bt:accuracy_m>%.2f</bt:accuracy_m><bt:heading_deg>%.2f</bt:heading_deg>"
    "</extensions></trkpt>\n"
)


def _gpx_point(lat: float, lon: float, time: str, accuracy: float, heading: float) -> str:
    extensions = ""
    if math.isfinite(accuracy):
        extensions += f"<bt:accuracy_m>{accuracy:.2f}</bt:accuracy_m>"
    if math.isfinite(heading):
        extensions += f"<bt:heading_deg>{heading:.2f}</bt:heading_deg>"
    if extensions:
        extensions = f"<extensions>{extensions}</extensions>"
    return f'<trkpt lat="{lat:.7f}" lon="{lon:.7f}"><time>{time}</time>{extensions}</trkpt>\n'


def gpx_stream(chunks: Iterable[TrackColumns], *, name: str, description: str, created: str) -> Iterator[bytes]:
    """GPX 1.1: ``metadata``, one ``trk`` named ``name``, one ``trkseg`` per gap-free stretch.

    Element order follows the GPX 1.1 schema (``wptType``: ele, time, ..., extensions). Accuracy
    (95 % circle, m) and heading (deg clockwise from north) go into ``extensions`` in our own
    namespace, which the schema allows (``<any namespace="##other">``); no ``hdop`` is invented.
    Latitudes are within [-90, 90] and longitudes within [-180, 180] as the schema's
    ``latitudeType``/``longitudeType`` require.
    """
    buffer = _Buffer()
    buffer.add(
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<gpx version="1.1" creator="badgetrack" xmlns="http://www.topografix.com/GPX/1/1" '
        'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
        f'xmlns:bt="{GPX_EXTENSION_NS}" '
        'xsi:schemaLocation="http://www.topografix.com/GPX/1/1 http://www.topografix.com/GPX/1/1/gpx.xsd">\n'
        f"<metadata><name>{escape(name)}</name><desc>{escape(description)}</desc><time>{created}</time></metadata>\n"
        f"<trk><name>{escape(name)}</name>\n"
    )
    open_segment = False
    last_time_s: float | None = None
    for chunk in chunks:
        n = len(chunk.time_s)
        if n == 0:
            continue
        time_s = np.asarray(chunk.time_s, dtype=np.float64)
        times = rfc3339_ms_each(time_s)
        # gap[i]: point i starts a new <trkseg> (first point ever, or a long silence before it).
        gap = np.empty(n, dtype=bool)
        gap[0] = not open_segment or (last_time_s is not None and time_s[0] - last_time_s > GPX_SEGMENT_GAP_S)
        gap[1:] = np.diff(time_s) > GPX_SEGMENT_GAP_S
        edges = sorted({0, n, *np.flatnonzero(gap).tolist()})
        fast = _all_finite(chunk.lat_deg, chunk.lon_deg, chunk.accuracy_m, chunk.heading_deg)
        lat, lon = chunk.lat_deg.tolist(), chunk.lon_deg.tolist()
        acc, hdg = chunk.accuracy_m.astype(np.float64).tolist(), headings_deg(chunk.heading_deg)
        pieces: list[str] = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            if gap[lo]:
                if open_segment:
                    pieces.append("</trkseg>\n")
                pieces.append("<trkseg>\n")
                open_segment = True
            if fast:
                rows: npt.NDArray[np.object_] = np.empty((hi - lo, 5), dtype=object)
                rows[:, 0] = lat[lo:hi]
                rows[:, 1] = lon[lo:hi]
                rows[:, 2] = times[lo:hi]
                rows[:, 3] = acc[lo:hi]
                rows[:, 4] = hdg[lo:hi]
                pieces.append((_GPX_POINT * (hi - lo)) % tuple(rows.ravel().tolist()))
            else:
                pieces.extend(
                    _gpx_point(lat[i], lon[i], times[i], acc[i], hdg[i])
                    for i in range(lo, hi)
                    if math.isfinite(lat[i]) and math.isfinite(lon[i])
                )
        last_time_s = float(time_s[-1])
        out = buffer.add("".join(pieces))
        if out:
            yield out
    if open_segment:
        buffer.add("</trkseg>\n")
    buffer.add("</trk>\n</gpx>\n")
    yield buffer.take()

