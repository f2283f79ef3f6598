"""Flattening of uplinks into the arrays ``fusion._kernel.run`` consumes.

One pass over the domain records; the only per-fix work besides copying is the geodetic -> NED
conversion, vectorised over all fixes of a call. Output rows are reserved per uplink with an
upper bound (one per step, one per standing segment, one per fix); the kernel reports how many it
used.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fusion.config import FilterConfig
from fusion.geodesy import LocalFrame
from fusion.uplink import Uplink

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass
class Packed:
    """Uplinks of one or several badges as flat arrays (see ``fusion._kernel.run``)."""

    badge_up: IntArray  # (badges + 1) offsets into the uplink arrays
    up_t0: FloatArray
    up_end: FloatArray
    up_seg: IntArray  # (uplinks + 1) offsets into the segment arrays
    up_fix: IntArray  # index into the fix arrays, -1 = none
    up_out: IntArray  # (uplinks + 1) offsets into the output rows
    seg_steps: IntArray
    seg_dur: FloatArray
    seg_amp4: FloatArray  # A^(1/4), the Weinberg factor
    seg_dpsi: FloatArray  # rad
    fix_t: FloatArray
    fix_n: FloatArray
    fix_e: FloatArray
    fix_psi: FloatArray
    fix_course: npt.NDArray[np.int8]
    fix_rpos: FloatArray  # variance per position axis, m^2
    fix_rpsi: FloatArray  # course variance, rad^2

    @property
    def n_out(self) -> int:
        return int(self.up_out[-1])


def pack(
    badges: Sequence[Sequence[Uplink]],
    frames: Sequence[LocalFrame | None],
    config: FilterConfig,
) -> Packed:
    """Pack the uplinks of each badge (badges[i] uses frames[i])."""
    n_up = sum(len(ups) for ups in badges)
    badge_up = np.zeros(len(badges) + 1, dtype=np.int64)
    up_t0 = np.empty(n_up)
    up_end = np.empty(n_up)
    up_seg = np.zeros(n_up + 1, dtype=np.int64)
    up_fix = np.full(n_up, -1, dtype=np.int64)
    up_out = np.zeros(n_up + 1, dtype=np.int64)
    steps: list[int] = []
    durations: list[float] = []
    amplitudes: list[float] = []
    dheadings: list[float] = []
    fix_t: list[float] = []
    fix_lat: list[float] = []
    fix_lon: list[float] = []
    fix_alt: list[float] = []
    fix_frame: list[int] = []
    fix_hacc: list[float] = []
    fix_course: list[float] = []
    fix_cacc: list[float] = []
    u = 0
    rows = 0
    for b, uplinks in enumerate(badges):
        frame = frames[b]
        for uplink in uplinks:
            t0 = float(uplink.t0)
            up_t0[u] = t0
            total = 0.0
            for segment in uplink.segments:
                steps.append(segment.steps)
                durations.append(segment.duration_s)
                amplitudes.append(segment.amplitude_ms2)
                dheadings.append(segment.dheading_deg)
                total += segment.duration_s
                rows += segment.steps if segment.steps > 0 else 1
            up_end[u] = t0 + total
            up_seg[u + 1] = len(steps)
            fix = uplink.fix
            if fix is not None:
                if frame is None:
                    log.warning("fix at t0=%s ignored: no local frame to convert it", uplink.t0)
                else:
                    up_fix[u] = len(fix_t)
                    fix_t.append(t0 + fix.offset_s)
                    fix_lat.append(fix.lat)
                    fix_lon.append(fix.lon)
                    fix_alt.append(float(fix.alt_m))
                    fix_frame.append(b)
                    fix_hacc.append(fix.hacc_m)
                    fix_course.append(math.nan if fix.course_deg is None else fix.course_deg)
                    fix_cacc.append(math.nan if fix.cacc_deg is None else float(fix.cacc_deg))
                    rows += 1
            u += 1
            up_out[u] = rows
        badge_up[b + 1] = u

    n_fix = len(fix_t)
    fix_n = np.empty(n_fix)
    fix_e = np.empty(n_fix)
    if n_fix:
        frame_index = np.asarray(fix_frame)
        lat = np.asarray(fix_lat)
        lon = np.asarray(fix_lon)
        alt = np.asarray(fix_alt)
        # Convert per distinct frame (usually one: a facility), vectorised.
        distinct: dict[LocalFrame, list[int]] = {}
        for b in np.unique(frame_index):
            frame = frames[int(b)]
            assert frame is not None
            distinct.setdefault(frame, []).append(int(b))
        for frame, members in distinct.items():
            mask = np.isin(frame_index, members)
            north, east = frame.to_ned(lat[mask], lon[mask], alt[mask])
            fix_n[mask] = north
            fix_e[mask] = east
    course = np.asarray(fix_course, dtype=np.float64)
    cacc = np.asarray(fix_cacc, dtype=np.float64)
    has_course = np.isfinite(course)
    cacc = np.where(np.isfinite(cacc), cacc, config.course_sigma_when_unknown_deg)
    cacc = np.maximum(cacc, config.min_course_sigma_deg)
    hacc = np.maximum(np.asarray(fix_hacc, dtype=np.float64), config.min_position_sigma_m)

    amp = np.maximum(np.asarray(amplitudes, dtype=np.float64), 0.0)
    return Packed(
        badge_up=badge_up,
        up_t0=up_t0,
        up_end=up_end,
        up_seg=up_seg,
        up_fix=up_fix,
        up_out=up_out,
        seg_steps=np.asarray(steps, dtype=np.int64),
        seg_dur=np.asarray(durations, dtype=np.float64),
        seg_amp4=np.sqrt(np.sqrt(amp)),
        seg_dpsi=np.radians(np.asarray(dheadings, dtype=np.float64)),
        fix_t=np.asarray(fix_t, dtype=np.float64),
        fix_n=fix_n,
        fix_e=fix_e,
        fix_psi=np.where(has_course, np.radians(np.nan_to_num(course)), 0.0),
        fix_course=has_course.astype(np.int8),
        fix_rpos=hacc * hacc,
        fix_rpsi=np.radians(cacc) ** 2,
    )
