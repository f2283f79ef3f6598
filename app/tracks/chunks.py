"""Track chunks: the fused points of one processed uplink, packed as arrays in one row.

One row per uplink instead of one per point: a 24 h track is ~2,900 rows instead of ~170,000,
read with one index range scan and turned into numpy arrays with ``np.frombuffer`` (no per-point
Python objects). Positions are stored geodetic (float64 lat/lon) so that readers need no frame;
heading and accuracy as float32 (0.0001° / sub-millimetre resolution is far below their noise).

A chunk row never spans more than ``MAX_CHUNK_SPAN_S`` of badge time: a long uplink (a wearer
standing still for hours sends few, long segments) is split into several rows, so that a range
read can bound its index scan with ``t_start >= start - MAX_CHUNK_SPAN_S``. Only the last row of an
uplink carries the filter checkpoint (``state_after``) and the events; the others have an empty
``state_after``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from typing import Any

import numpy as np
import numpy.typing as npt

from fusion.geodesy import LocalFrame
from fusion.track import TrackPoints

MAX_CHUNK_SPAN_S = 3600.0

F64 = np.dtype("<f8")
F32 = np.dtype("<f4")


@dataclass(frozen=True)
class TrackArrays:
    """Track points in geodetic form: float64 time/lat/lon, float32 heading/accuracy (as stored).

    ``time_s`` is badge time in Unix seconds; ``heading_deg`` clockwise from north in [0, 360);
    ``accuracy_m`` the radius of the 95 % circle.
    """

    time_s: npt.NDArray[np.float64]
    lat_deg: npt.NDArray[np.float64]
    lon_deg: npt.NDArray[np.float64]
    heading_deg: npt.NDArray[np.float32]
    accuracy_m: npt.NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @classmethod
    def empty(cls) -> TrackArrays:
        return cls(np.empty(0, F64), np.empty(0, F64), np.empty(0, F64), np.empty(0, F32), np.empty(0, F32))

    @classmethod
    def concat(cls, parts: Sequence[TrackArrays]) -> TrackArrays:
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(*(np.concatenate([getattr(part, f.name) for part in parts]) for f in fields(cls)))

    def take(self, index: slice | npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> TrackArrays:
        return TrackArrays(*(getattr(self, f.name)[index] for f in fields(self)))

    def between(self, start_s: float, end_s: float) -> TrackArrays:
        """Points with ``start_s <= time_s < end_s``."""
        if len(self) and start_s <= self.time_s[0] and self.time_s[-1] < end_s:
            return self
        return self.take((self.time_s >= start_s) & (self.time_s < end_s))

    @classmethod
    def from_points(cls, points: TrackPoints, frame: LocalFrame | None) -> TrackArrays:
        """Geodetic, stored-precision form of filter output (empty without a frame)."""
        if len(points) == 0 or frame is None:
            return cls.empty()
        lat_deg, lon_deg = points.geodetic(frame)
        return cls(
            np.ascontiguousarray(points.time_s, dtype=F64),
            np.ascontiguousarray(lat_deg, dtype=F64),
            np.ascontiguousarray(lon_deg, dtype=F64),
            np.ascontiguousarray(np.degrees(points.heading_rad), dtype=F32),
            np.ascontiguousarray(points.accuracy_m, dtype=F32),
        )


def to_datetime(time_s: float) -> datetime:
    return datetime.fromtimestamp(time_s, tz=UTC)


def chunk_rows(
    *,
    badge_id: int,
    uplink_id: int,
    t0_s: float,
    end_s: float,
    arrays: TrackArrays,
    state_after: bytes,
    events: dict[str, Any] | None,
) -> list[dict[str, Any]]:
    """The ``track_chunks`` rows of one processed uplink (at least one, even without points).

    Row k holds the points with ``t0 + k·span <= time < t0 + (k+1)·span``; the last row ends at the
    uplink's end (or its last point, if later) and carries the checkpoint.
    """
    last_time_s = float(arrays.time_s[-1]) if len(arrays) else end_s
    final_end_s = max(end_s, last_time_s, t0_s)
    n_rows = max(1, math.ceil((final_end_s - t0_s) / MAX_CHUNK_SPAN_S))
    # Which row each point goes to, only when there are several rows: an uplink of under an
    # hour (nearly every one) is one row of all its points, and np.clip and the floor division
    # on a handful of points were a tenth of the filter step's CPU.
    index = (np.clip(((arrays.time_s - t0_s) // MAX_CHUNK_SPAN_S).astype(np.int64), 0, n_rows - 1)
             if len(arrays) and n_rows > 1 else None)
    rows: list[dict[str, Any]] = []
    for k in range(n_rows):
        part = arrays.take(index == k) if index is not None else arrays
        final = k == n_rows - 1
        start_s = t0_s + k * MAX_CHUNK_SPAN_S
        row_end_s = final_end_s if final else start_s + MAX_CHUNK_SPAN_S
        if not final and len(part) == 0:
            continue  # nothing to read there; only the final row is needed for the checkpoint
        rows.append(
            {
                "badge_id": badge_id,
                "t_start": to_datetime(start_s),
                "uplink_id": uplink_id,
                "t_end": to_datetime(row_end_s),
                "n_points": len(part),
                "time_s": part.time_s.astype(F64, copy=False).tobytes(),
                "lat_deg": part.lat_deg.astype(F64, copy=False).tobytes(),
                "lon_deg": part.lon_deg.astype(F64, copy=False).tobytes(),
                "heading_deg": part.heading_deg.astype(F32, copy=False).tobytes(),
                "accuracy_m": part.accuracy_m.astype(F32, copy=False).tobytes(),
                "state_after": state_after if final else b"",
                "events": events if final else None,
            }
        )
    return rows


def decode_chunk(
    time_s: bytes, lat_deg: bytes, lon_deg: bytes, heading_deg: bytes, accuracy_m: bytes
) -> TrackArrays:
    """Arrays of one stored row (zero-copy views of the fetched bytes)."""
    return TrackArrays(
        np.frombuffer(time_s, dtype=F64),
        np.frombuffer(lat_deg, dtype=F64),
        np.frombuffer(lon_deg, dtype=F64),
        np.frombuffer(heading_deg, dtype=F32),
        np.frombuffer(accuracy_m, dtype=F32),
    )


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def events_json(output: Any, uplink: Any) -> dict[str, Any]:
    """JSON-safe record of what the filter noticed at this uplink (gaps, fixes, flags)."""
    return {
        "gaps": [[float(gap.start_s), float(gap.end_s)] for gap in output.gaps],
        "fixes": [
            {
                "time_s": float(fix.time_s),
                "accepted": bool(fix.accepted),
                "nis": _finite_or_none(float(fix.nis)),
                "reinitialised": bool(fix.reinitialised),
            }
            for fix in output.fixes
        ],
        "panic": bool(uplink.panic),
        "fix_failed": bool(uplink.fix_failed),
    }
