"""Domain records of one badge uplink (protocol v1), as the badge means them.

These are what the payload decoder (``ingest.codec``) produces, what its encoder turns back into
bytes, what the simulator emits and what the filter consumes. Values carry the protocol's own
resolution (0.1 s, 0.01 m/s², 0.01°, 1e-7°, cm), so a record built by the simulator encodes to
bytes and decodes back to an equal record.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

# Protocol v1's sizes and field ranges, declared once: ``ingest.codec`` packs the bytes, the
# simulator packs a slot's segments into payloads that fit (badge-uplink-v1.md).
MAX_PAYLOAD_BYTES: Final = 51  # EU868 DR0-DR2
HEADER_SIZE: Final = 6
SEGMENT_SIZE: Final = 7
FIX_SIZE: Final = 17
STATUS_SIZE: Final = 3
DURATION_TICKS_PER_S: Final = 10  # segment duration and fix offset resolution 0.1 s
SEGMENT_MAX_STEPS: Final = 255  # u8
SEGMENT_MAX_TICKS: Final = 65535  # u16
# A segment closes when its raw gyro integral reaches +-15 deg (badge-uplink-v1.md), so a segment
# with |dheading| >= 15 deg ended at that crossing: in mid-turn, its turn at its end.
SEGMENT_HEADING_LIMIT_DEG: Final = 15.0


def payload_size(n_segments: int, has_fix: bool, has_status: bool) -> int:
    """Bytes of an uplink payload: 6 + 7n + 17G + 3S."""
    return (
        HEADER_SIZE
        + SEGMENT_SIZE * n_segments
        + (FIX_SIZE if has_fix else 0)
        + (STATUS_SIZE if has_status else 0)
    )


@dataclass(frozen=True, slots=True)
class Segment:
    """Consecutive steps with one mean amplitude; heading increment spread evenly over them."""

    steps: int  # 0 = standing still
    duration_s: float  # > 0, resolution 0.1 s
    amplitude_ms2: float  # mean per-step a_z,max - a_z,min; 0 when steps == 0
    dheading_deg: float  # raw gyro-z integral over the segment, bias included, clockwise positive


@dataclass(frozen=True, slots=True)
class Fix:
    """One GNSS fix; ``offset_s`` is its time after the uplink's ``t0``."""

    offset_s: float
    lat: float  # degrees, WGS84
    lon: float  # degrees, WGS84
    alt_m: int  # ellipsoidal height
    hacc_m: float  # horizontal 1-sigma accuracy reported by the receiver
    course_deg: float | None  # course over ground, None while standing
    cacc_deg: int | None  # course 1-sigma accuracy, None when not available


@dataclass(frozen=True, slots=True)
class Status:
    battery_pct: int | None  # None = unknown
    firmware: int
    temperature_c: int


@dataclass(frozen=True, slots=True)
class Uplink:
    """A decoded fPort-1 uplink: motion segments from ``t0`` on, optionally a fix and a status."""

    t0: int  # Unix seconds (UTC), start of segment 0, whole seconds
    segments: tuple[Segment, ...] = ()
    fix: Fix | None = None
    status: Status | None = None
    panic: bool = False
    fix_failed: bool = False
    version: int = field(default=1)

    @property
    def duration_s(self) -> float:
        return sum(segment.duration_s for segment in self.segments)

    @property
    def end_s(self) -> float:
        """Badge time at which the last segment ends: the next uplink's t0 if none was lost."""
        return self.t0 + self.duration_s

    @property
    def fix_time_s(self) -> float | None:
        return None if self.fix is None else self.t0 + self.fix.offset_s
