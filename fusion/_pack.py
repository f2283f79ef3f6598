"""Flattening of uplinks into the arrays ``fusion._kernel.run`` consumes.

Column layouts are the ``UP_*``, ``UI_*``, ``SEG_*`` and ``FIX_*`` constants of
``fusion._kernel``. Output rows are reserved per uplink with an upper bound (one per step, one per
standing segment, one per fix); the kernel reports how many it used. ``pack`` serves any number
of badges, ``flat_one`` is the lean path for the real-time case of one uplink. Both convert each
fix with ``LocalFrame.ned_of_fix`` (the same arithmetic, so replaying a fleet and processing
uplink by uplink agree bit for bit).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fusion import _kernel as K
from fusion.config import FilterConfig
from fusion.geodesy import LocalFrame
from fusion.uplink import Fix, Uplink

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass
class Packed:
    """Uplinks of one or several badges as flat arrays (see ``fusion._kernel.run``)."""

    badge_up: IntArray  # (badges + 1) offsets into the uplink rows
    up_f: FloatArray  # (uplinks, 2): t0, end
    up_i: IntArray  # (uplinks + 1, 3): first segment, fix index or -1, first output row
    seg: FloatArray  # (segments, 4): steps, duration s, A^(1/4), dheading rad
    fix: FloatArray  # (fixes, 7): time, N, E, course rad, has course, R_pos m^2, R_psi rad^2

    @property
    def n_out(self) -> int:
        return int(self.up_i[-1, K.UI_OUT])

    @property
    def n_uplinks(self) -> int:
        return int(self.up_f.shape[0])


def _usable(fix: Fix, frame: LocalFrame | None, t0: int) -> bool:
    """A fix the filter can use: a frame to convert it and finite numbers (decoded fixes always
    are; this guards hand-built records, since one NaN would poison the state for good)."""
    if frame is None:
        log.warning("fix at t0=%s ignored: no local frame to convert it", t0)
        return False
    values = (fix.offset_s, fix.lat, fix.lon, float(fix.alt_m), fix.hacc_m)
    if not all(math.isfinite(v) for v in values) or (
        fix.course_deg is not None and not math.isfinite(fix.course_deg)
    ):
        log.warning("fix at t0=%s ignored: non-finite values", t0)
        return False
    return True


def _fix_sigmas(fix: Fix, config: FilterConfig) -> tuple[float, float, float, float]:
    """(has course, course rad, R_pos, R_psi) with the config's floors applied."""
    hacc = max(fix.hacc_m, config.min_position_sigma_m)
    if fix.course_deg is None:
        has_course, course = 0.0, 0.0
    else:
        has_course, course = 1.0, math.radians(fix.course_deg)
    cacc = config.course_sigma_when_unknown_deg if fix.cacc_deg is None else float(fix.cacc_deg)
    cacc = max(cacc, config.min_course_sigma_deg)
    return has_course, course, hacc * hacc, math.radians(cacc) ** 2


def _segment_row(
    steps: int, duration_s: float, amplitude_ms2: float, dheading_deg: float
) -> tuple[float, float, float, float]:
    return (
        float(steps),
        duration_s,
        math.sqrt(math.sqrt(amplitude_ms2)) if amplitude_ms2 > 0.0 else 0.0,
        math.radians(dheading_deg),
    )


def flat_one(
    uplink: Uplink, frame: LocalFrame | None, config: FilterConfig
) -> tuple[list[float], int, bool]:
    """One uplink as the flat list ``fusion._kernel.run_one`` takes (layout FLAT_*), with the
    number of output rows to reserve and whether a usable fix is present."""
    t0 = float(uplink.t0)
    flat = [t0, 0.0, float(len(uplink.segments)), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    rows = 0
    total = 0.0
    for segment in uplink.segments:
        flat.extend(_segment_row(segment.steps, segment.duration_s, segment.amplitude_ms2, segment.dheading_deg))
        rows += segment.steps if segment.steps > 0 else 1
        total += segment.duration_s
    flat[K.FLAT_END] = t0 + total
    f = uplink.fix
    has_fix = f is not None and _usable(f, frame, uplink.t0)
    if has_fix:
        assert f is not None and frame is not None
        north, east = frame.ned_of_fix(f.lat, f.lon, float(f.alt_m))
        has_course, course, r_pos, r_psi = _fix_sigmas(f, config)
        flat[K.FLAT_HAS_FIX] = 1.0
        flat[K.FLAT_FIX : K.FLAT_FIX + K.N_FIX_COLS] = [
            t0 + f.offset_s, north, east, course, has_course, r_pos, r_psi
        ]
        rows += 1
    return flat, rows, has_fix


def pack(
    badges: Sequence[Sequence[Uplink]],
    frames: Sequence[LocalFrame | None],
    config: FilterConfig,
) -> Packed:
    """Pack the uplinks of each badge (badges[i] uses frames[i])."""
    badge_up = [0]
    up_f: list[tuple[float, float]] = []
    up_i: list[tuple[int, int, int]] = []
    seg_raw: list[tuple[int, float, float, float]] = []
    fix_rows: list[tuple[float, float, float, float, float, float, float]] = []
    append_segment = seg_raw.append
    rows = 0
    for b, uplinks in enumerate(badges):
        frame = frames[b]
        for uplink in uplinks:
            t0 = float(uplink.t0)
            first_segment = len(seg_raw)
            first_row = rows
            total = 0.0
            for segment in uplink.segments:
                steps = segment.steps
                append_segment((steps, segment.duration_s, segment.amplitude_ms2, segment.dheading_deg))
                total += segment.duration_s
                rows += steps if steps > 0 else 1
            fix_index = -1
            fix = uplink.fix
            if fix is not None and _usable(fix, frame, uplink.t0):
                assert frame is not None
                fix_index = len(fix_rows)
                has_course, course, r_pos, r_psi = _fix_sigmas(fix, config)
                north, east = frame.ned_of_fix(fix.lat, fix.lon, float(fix.alt_m))
                fix_rows.append((t0 + fix.offset_s, north, east, course, has_course, r_pos, r_psi))
                rows += 1
            up_f.append((t0, t0 + total))
            up_i.append((first_segment, fix_index, first_row))
        badge_up.append(len(up_f))
    up_i.append((len(seg_raw), -1, rows))

    seg = np.array(seg_raw, dtype=np.float64).reshape(len(seg_raw), 4)
    seg[:, K.SEG_AMP4] = np.sqrt(np.sqrt(np.fmax(seg[:, K.SEG_AMP4], 0.0)))  # as _segment_row
    seg[:, K.SEG_DPSI] = np.radians(seg[:, K.SEG_DPSI])
    fixes = np.array(fix_rows, dtype=np.float64).reshape(len(fix_rows), K.N_FIX_COLS)
    return Packed(
        np.array(badge_up, dtype=np.int64),
        np.array(up_f, dtype=np.float64).reshape(len(up_f), 2),
        np.array(up_i, dtype=np.int64),
        seg,
        fixes,
    )
