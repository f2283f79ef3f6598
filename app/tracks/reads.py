"""Reading stored tracks: streamed range reads, the smoothed track, positions at an instant.

A range read is one index range scan of ``track_chunks`` on (badge_id, t_start): rows never
span more than ``MAX_CHUNK_SPAN_S`` of badge time, so ``t_start >= start - MAX_CHUNK_SPAN_S``
bounds the scan from below (and prunes PostgreSQL day partitions). Rows are fetched ``yield_per``
at a time (a server-side cursor on PostgreSQL) and turned into numpy views of their bytes, so a
day's track (~170,000 points) is never held as ORM objects.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.common.time import as_utc
from app.db.models import Badge, Facility, TrackChunk
from app.tracks.archive import archived_after, checkpoint_ending_by
from app.tracks.chunks import MAX_CHUNK_SPAN_S, TrackArrays, decode_chunk, to_datetime
from fusion.config import FilterConfig
from fusion.geodesy import LocalFrame
from ingest.codec import decode_uplink

__all__ = [
    "BadgePosition", "SmoothedRange", "TrackArrays", "iter_track", "positions_at", "read_track", "smoothed_range",
    "smoothed_track",
]

CHUNKS_PER_FETCH = 256
DEFAULT_POSITION_WINDOW_S = 3600.0
_SPAN = timedelta(seconds=MAX_CHUNK_SPAN_S)

BBox = tuple[float, float, float, float]  # min_lon, min_lat, max_lon, max_lat


def iter_track(session: Session, badge_id: int, start: datetime, end: datetime) -> Iterator[TrackArrays]:
    """The badge's real-time track points with ``start <= time < end``, chunk by chunk, in time order."""
    start, end = as_utc(start), as_utc(end)
    if end <= start:
        return
    start_s, end_s = start.timestamp(), end.timestamp()
    query = (
        select(TrackChunk.time_s, TrackChunk.lat_deg, TrackChunk.lon_deg, TrackChunk.heading_deg, TrackChunk.accuracy_m)
        .where(
            TrackChunk.badge_id == badge_id,
            TrackChunk.t_start >= start - _SPAN,
            TrackChunk.t_start < end,
            TrackChunk.t_end >= start,
            TrackChunk.n_points > 0,
        )
        # (t_start, t_end): the canonical order; back-to-back uplinks may share a whole-second t0.
        .order_by(TrackChunk.t_start, TrackChunk.t_end)
        .execution_options(yield_per=CHUNKS_PER_FETCH)
    )
    for row in session.execute(query):
        arrays = decode_chunk(*row).between(start_s, end_s)
        if len(arrays):
            yield arrays


def read_track(session: Session, badge_id: int, start: datetime, end: datetime) -> TrackArrays:
    """``iter_track`` concatenated."""
    return TrackArrays.concat(list(iter_track(session, badge_id, start, end)))


@dataclass(frozen=True, slots=True)
class SmoothedRange:
    """The smoothed track of a range and the distance walked in it, in hindsight.

    ``walked_m``: the steps ending in (start, end], each counted with the RTS-smoothed step
    constant of its own point (``fusion.distance.walked_distance``); ``walked_sigma_m`` its
    standard deviation from the smoothed uncertainty of K; ``steps`` how many. None when no
    fix ever placed the badge in the replay (no K to count steps with)."""

    points: TrackArrays
    walked_m: float | None
    walked_sigma_m: float | None
    steps: int


def smoothed_range(
    session: Session, badge_id: int, start: datetime, end: datetime, frame: LocalFrame,
    config: FilterConfig | None = None, *, distance: bool = True,
) -> SmoothedRange:
    """The fixed-interval (RTS) smoothed track in [start, end) and the distance walked in it.

    Replays the stored raw uplinks from the checkpoint of the newest processed uplink that ended
    at or before ``start`` (a fresh filter if none) up to ``end`` through ``fusion.smoother.smooth``;
    the smoothed points use the timestamps of the real-time ones of that replay, except where the
    smoother dropped a multipath fix in hindsight (its point goes; a fix the real-time gate had
    rejected may then pass and add one). Only ``between(start, end)`` is relied on here. The
    distance comes from a second replay of the same uplinks with the hindsight style detector
    (``fusion.distance``; the smoothed track's polyline would round the corners); without
    ``distance`` that replay is skipped and the walked figures are None.
    """
    from fusion.distance import walked_distance  # heavy (numba) and only needed here
    from fusion.smoother import smooth

    start, end = as_utc(start), as_utc(end)
    if end <= start:
        return SmoothedRange(TrackArrays.empty(), None, None, 0)
    start_s, end_s = start.timestamp(), end.timestamp()
    checkpoint, state = checkpoint_ending_by(session, badge_id, start_s)
    after = checkpoint.key if checkpoint is not None else None
    uplinks = [decode_uplink(item.payload) for item in archived_after(session, badge_id, after, before_t0=end_s)]
    if not uplinks:
        return SmoothedRange(TrackArrays.empty(), None, None, 0)
    points = smooth(state, uplinks, frame, config)
    track = TrackArrays.from_points(points.between(start_s, end_s), frame)
    if not distance:
        return SmoothedRange(track, None, None, 0)
    steps = walked_distance(state, uplinks, frame, config)
    walked_m = steps.walked_m(start_s, end_s)
    count = steps.count(start_s, end_s)
    sigma_m = steps.walked_sigma_m(start_s, end_s)
    known = math.isfinite(walked_m) and math.isfinite(sigma_m)
    return SmoothedRange(track, walked_m if known else None, sigma_m if known else None, count)


def smoothed_track(
    session: Session, badge_id: int, start: datetime, end: datetime, frame: LocalFrame,
    config: FilterConfig | None = None,
) -> TrackArrays:
    """The points of ``smoothed_range`` (no distance replay)."""
    return smoothed_range(session, badge_id, start, end, frame, config, distance=False).points


@dataclass(frozen=True, slots=True)
class BadgePosition:
    dev_eui: str
    badge_id: int
    facility_id: int
    time: datetime
    lat: float
    lon: float
    accuracy_m: float
    heading_deg: float


def _inside(bbox: BBox | None, lat: float, lon: float) -> bool:
    if bbox is None:
        return True
    min_lon, min_lat, max_lon, max_lat = bbox
    return min_lon <= lon <= max_lon and min_lat <= lat <= max_lat


def positions_at(
    session: Session, facility_id: int | None, at: datetime | None, bbox: BBox | None
) -> list[BadgePosition]:
    """Where the badges of a facility (None: all facilities, for operators) were.

    ``at`` None: each badge's latest fused position (from the badge rows, no history read).
    Otherwise each badge's last track point at or before ``at`` that is at most the facility's
    ``offline_timeout_s`` old (a badge silent for longer was not known to be anywhere). Sorted by
    dev_eui; ``bbox`` = (min_lon, min_lat, max_lon, max_lat), inclusive.
    """
    badge_filter = [] if facility_id is None else [Badge.facility_id == facility_id]
    if at is None:
        rows = session.execute(
            select(Badge.dev_eui, Badge.id, Badge.facility_id, Badge.position_time, Badge.position_lat,
                   Badge.position_lon, Badge.position_accuracy_m, Badge.position_heading_deg)
            .where(Badge.position_lat.is_not(None), Badge.position_time.is_not(None), *badge_filter)
            .order_by(Badge.dev_eui)
        ).all()
        return [
            BadgePosition(dev_eui, badge_id, fac_id, time, lat, lon, accuracy or 0.0, heading or 0.0)
            for dev_eui, badge_id, fac_id, time, lat, lon, accuracy, heading in rows
            if time is not None and lat is not None and lon is not None and _inside(bbox, lat, lon)
        ]
    at = as_utc(at)
    at_s = at.timestamp()
    facility_rows = session.execute(
        select(Facility.id, Facility.offline_timeout_s).where(
            *([Facility.id == facility_id] if facility_id is not None else []))
    ).all()
    windows = {fid: float(timeout or DEFAULT_POSITION_WINDOW_S) for fid, timeout in facility_rows}
    if not windows:
        return []
    widest = timedelta(seconds=max(windows.values()))
    chunk_rows = session.execute(
        select(Badge.dev_eui, Badge.id, Badge.facility_id, TrackChunk.time_s, TrackChunk.lat_deg,
               TrackChunk.lon_deg, TrackChunk.heading_deg, TrackChunk.accuracy_m)
        .join(Badge, Badge.id == TrackChunk.badge_id)
        .where(
            # "All badges at an instant": the t_start index (and partition pruning) bounds the scan.
            TrackChunk.t_start >= at - widest - _SPAN,
            TrackChunk.t_start <= at,
            TrackChunk.t_end >= at - widest,
            TrackChunk.n_points > 0,
            *badge_filter,
        )
        .execution_options(yield_per=CHUNKS_PER_FETCH)
    )
    best: dict[int, BadgePosition] = {}
    for dev_eui, badge_id, fac_id, time_blob, lat_blob, lon_blob, heading_blob, accuracy_blob in chunk_rows:
        arrays = decode_chunk(time_blob, lat_blob, lon_blob, heading_blob, accuracy_blob)
        index = int(arrays.time_s.searchsorted(at_s, side="right")) - 1
        if index < 0:
            continue
        time_s = float(arrays.time_s[index])
        if time_s < at_s - windows.get(fac_id, DEFAULT_POSITION_WINDOW_S):
            continue
        current = best.get(badge_id)
        if current is not None and current.time.timestamp() >= time_s:
            continue
        best[badge_id] = BadgePosition(
            dev_eui, badge_id, fac_id, to_datetime(time_s), float(arrays.lat_deg[index]),
            float(arrays.lon_deg[index]), float(arrays.accuracy_m[index]), float(arrays.heading_deg[index]),
        )
    return sorted((p for p in best.values() if _inside(bbox, p.lat, p.lon)), key=lambda p: p.dev_eui)
