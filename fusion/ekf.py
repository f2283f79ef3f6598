"""The per-badge extended Kalman filter of FUSION.md: PDR predicted per step, corrected by GNSS.

``BadgeFilter`` holds one badge's state and processes its uplinks in badge-time order. The
arithmetic lives in the compiled kernel ``fusion._kernel`` (closed-form sparse predict, 2/3-row
update); this module packs uplinks for it, keeps the state between calls, serialises it and turns
the kernel's arrays back into records. ``process_batch`` runs many badges in one kernel call
(fleet replay, reprocessing, the benchmark).

Model summary (details and choices: docs/fusion.md):
- state x = [N, E, psi, b_z, dK] in the facility's local NED frame;
- per step: d = (K - dK) A^(1/4); N += d cos psi; E += d sin psi; psi += (omega_raw - b_z) dt;
- a standing segment propagates heading and time only;
- each fix is applied at its own time t0 + offset (segment split there), position always,
  course when given; chi-square gate; re-initialisation after consecutive rejections;
- lost uplinks inflate the position covariance by v_max * gap;
- additions (docs/fusion.md, "Model additions"): zero-angular-rate update once per stand,
  dK noise at step-style changes, turn-induced position and course noise, a fix's course dropped
  when only the course fails the gate.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from fusion import _kernel as K
from fusion._pack import Packed, flat_one, pack
from fusion.config import FilterConfig
from fusion.geodesy import LocalFrame
from fusion.track import TrackPoints
from fusion.uplink import Uplink

log = logging.getLogger(__name__)

__all__ = ["BadgeFilter", "FilterOutput", "FixOutcome", "Gap", "process_batch"]


@dataclass(frozen=True, slots=True)
class Gap:
    """Lost uplinks: no data between ``start_s`` (previous end) and ``end_s`` (this t0)."""

    start_s: float
    end_s: float

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True, slots=True)
class FixOutcome:
    """What the filter did with one fix.

    ``accepted``: the fix passed the gate and updated the state (or initialised it, then
    ``initialised`` is True and ``nis`` is 0). ``reinitialised``: it failed the gate as the
    ``reinit_after_rejections``-th in a row (or rejected an origin no fix had confirmed,
    ``reinit_after_rejections_of_origin``) and the position was restarted on it.
    ``course_rejected``: the fix failed the gate with its course but passed without it, and was
    applied as a position-only fix (``nis`` is the failed 3-dof statistic).
    ``withdrew_previous``: the fix failed the gate, but the filter without the last accepted
    sparse fix explained the fixes since better; the filter continued from that copy and applied
    this one (``nis`` is against the copy).
    """

    time_s: float
    accepted: bool
    nis: float
    reinitialised: bool
    initialised: bool = False
    course_rejected: bool = False  # accepted, but its course failed the gate and was dropped
    # accepted after withdrawing the last accepted fix, which the filter now takes for an outlier
    # (docs/fusion.md, "Withdrawing an accepted fix")
    withdrew_previous: bool = False


@dataclass
class FilterOutput:
    points: TrackPoints
    gaps: list[Gap] = field(default_factory=list)
    fixes: list[FixOutcome] = field(default_factory=list)


@dataclass
class _History:
    """Per output point, what the RTS smoother needs (layouts: fusion._kernel HX_*, HP_*).

    hx[k] = x_pred (state before the point's update; equals x_post when there was none), x_post,
    chain-break flag (the point does not follow from its predecessor by the model:
    initialisation, re-initialisation, first course), the step-style changes detected so far
    (``fusion.distance``); hp[k] = upper triangles of P_pred and P_post and the non-identity
    entries of the transition Jacobian from point k-1 to k.
    """

    hx: npt.NDArray[np.float64]  # (n, 12)
    hp: npt.NDArray[np.float64]  # (n, 37)


@dataclass
class _RunResult:
    packed: Packed
    out: npt.NDArray[np.float64]  # (5, rows): t, N, E, psi, 95 % radius; rows reserved per uplink
    up_res: npt.NDArray[np.float64]  # (uplinks, 2): points written, gap s
    fix_res: npt.NDArray[np.float64]  # (fixes, 3): status, NIS, applied R_pos
    hx: npt.NDArray[np.float64] | None
    hp: npt.NDArray[np.float64] | None

    def rows(self, badge: int) -> slice:
        """Output rows of one badge (the kernel writes them contiguously)."""
        p = self.packed
        u_lo, u_hi = int(p.badge_up[badge]), int(p.badge_up[badge + 1])
        start = int(p.up_i[u_lo, K.UI_OUT])
        return slice(start, start + int(self.up_res[u_lo:u_hi, K.UR_NPTS].sum()))

    def output(self, badge: int) -> FilterOutput:
        """FilterOutput of one badge of the run."""
        p = self.packed
        u_lo, u_hi = int(p.badge_up[badge]), int(p.badge_up[badge + 1])
        block = self.out[:, self.rows(badge)]
        points = TrackPoints.trusted(block[0], block[1], block[2], block[3], block[4])
        t0 = p.up_f[u_lo:u_hi, K.UP_T0]
        gap = self.up_res[u_lo:u_hi, K.UR_GAP]
        with_gap = np.flatnonzero(gap > 0.0)
        gaps = [
            Gap(start, end)
            for start, end in zip((t0[with_gap] - gap[with_gap]).tolist(), t0[with_gap].tolist(), strict=True)
        ]
        fix_index = p.up_i[u_lo:u_hi, K.UI_FIX]
        with_fix = np.flatnonzero(fix_index >= 0)
        fixes: list[FixOutcome] = []
        if with_fix.size:
            fi = fix_index[with_fix]
            times = np.minimum(np.maximum(p.fix[fi, K.FIX_T], t0[with_fix]), p.up_f[u_lo:u_hi, K.UP_END][with_fix])
            for time_s, status, nis, withdrew in zip(
                times.tolist(), self.fix_res[fi, K.FR_STATUS].tolist(), self.fix_res[fi, K.FR_NIS].tolist(),
                self.fix_res[fi, K.FR_WITHDREW].tolist(), strict=True
            ):
                fixes.append(_fix_outcome(time_s, status, nis, withdrew))
        return FilterOutput(points=points, gaps=gaps, fixes=fixes)

    def history(self, badge: int) -> _History:
        assert self.hx is not None and self.hp is not None
        rows = self.rows(badge)
        return _History(hx=self.hx[rows], hp=self.hp[rows])


_ACCEPTED = (float(K.FIX_ACCEPTED), float(K.FIX_COURSE_REJECTED))
_NO_HX = np.zeros((1, K.N_HX))
_NO_HP = np.zeros((1, K.N_HP))


def _run(
    X: npt.NDArray[np.float64],
    P: npt.NDArray[np.float64],
    FS: npt.NDArray[np.float64],
    IS: npt.NDArray[np.int64],
    params: npt.NDArray[np.float64],
    packed: Packed,
    record: bool,
) -> _RunResult:
    n_out = packed.n_out
    out = np.empty((5, n_out))
    up_res = np.empty((packed.n_uplinks, 2))
    fix_res = np.empty((packed.fix.shape[0], K.N_FR))  # the kernel processes (and sets) every fix
    if record:
        hx = np.empty((n_out, K.N_HX))
        hp = np.empty((n_out, K.N_HP))
    else:
        hx, hp = _NO_HX, _NO_HP
    K.run(X, P, FS, IS, params, packed.badge_up, packed.up_f, packed.up_i, packed.seg, packed.fix,
          out, up_res, fix_res, record, hx, hp)
    return _RunResult(packed, out, up_res, fix_res, hx if record else None, hp if record else None)


def _fix_outcome(time_s: float, status: float, nis: float, withdrew: float) -> FixOutcome:
    """A fix's outcome from the kernel's result row (status code, NIS, withdrawn index or -1)."""
    initialised = status == K.FIX_INITIALISED
    return FixOutcome(
        time_s=time_s,
        accepted=status in _ACCEPTED or initialised,
        nis=nis,
        reinitialised=status == K.FIX_REINITIALISED,
        initialised=initialised,
        course_rejected=status == K.FIX_COURSE_REJECTED,
        withdrew_previous=withdrew != -1.0,
    )


def _log_reinitialised(outcome: FixOutcome) -> None:
    log.info(
        "filter re-initialised on a fix after consecutive gate rejections",
        extra={"fix_time_s": outcome.time_s, "nis": outcome.nis},
    )


# Checkpoint layout: version, flags, time, gap seconds, x, upper triangle of P, counters; version
# 2 appends the reference A^(1/4) of the step-style detector, the ZARU / style / dropped-course
# counters and the consecutive dropped-course count.
# Version 3 appends the noise learnt per badge (alpha and beta of the R scale, see
# ``fusion._kernel.learn_hacc_scale``). Older checkpoints still load: version 1 (written before the
# model additions) without a reference amplitude (the next walking segment sets it) and with zero
# counters; versions 1 and 2 with nothing learnt yet (the prior).
# Version 4 appends the step constant remembered per step style (``fusion._kernel.remember_style``:
# STYLE_SLOTS slots of A^(1/4), dK, its variance; float32, the precision the kernel stores them
# at); older versions load with no style remembered (the next style changes fill it).
# Version 5 appends the stand in progress (``fusion._kernel.update_zero_rate``: its raw gyro
# integral and duration); older versions load with none (the stand restarts).
# Version 6 appends the time of the last fix seen and whether a copy of the filter without the
# last accepted sparse fix is carried (``fusion._kernel.run``, "Withdrawing an accepted fix"),
# then, only when one is, the two explanations' costs and the copy: x, the upper triangle of P,
# its float state (N_FS_FILTER doubles) and its integer state (N_IS int64). Older versions load
# with no copy and no last fix (the next fix counts as sparse).
# Version 7 inserts, before the copy flag, whether the position rests on its (re-)initialising fix
# alone (u8; its copy's integer state has that entry too); older versions load as confirmed (a
# badge with a checkpoint has been running on accepted fixes).
# Version 8 inserts, after the time of the last fix, the log posterior odds of the learnt R scale
# against the prior one (``fusion._kernel.update_scale_evidence``; double; the copy's float state
# has that entry too); older versions load with the odds their alpha and beta imply (``_log_odds_
# of``), 0 where nothing was learnt.
_CHECKPOINT_VERSION = 8
_CHECKPOINT_V1 = struct.Struct("<BBdd5d15dQIIIIIIB")
_CHECKPOINT_V2_TAIL = struct.Struct("<dIIIIB")
_CHECKPOINT_V3_TAIL = struct.Struct("<dd")
_CHECKPOINT_V2 = struct.Struct(_CHECKPOINT_V1.format + _CHECKPOINT_V2_TAIL.format[1:])
_CHECKPOINT_V3 = struct.Struct(_CHECKPOINT_V2.format + _CHECKPOINT_V3_TAIL.format[1:])
_BANK_FS = range(K.FS_STYLE_BANK, K.FS_STYLE_BANK + K.STYLE_SLOTS * K.STYLE_SLOT_SIZE)
_CHECKPOINT_V4_TAIL = struct.Struct(f"<{len(_BANK_FS)}f")
_CHECKPOINT_V4 = struct.Struct(_CHECKPOINT_V3.format + _CHECKPOINT_V4_TAIL.format[1:])
_STAND_FS = (K.FS_STAND_DPSI, K.FS_STAND_S)
_CHECKPOINT_V5_TAIL = struct.Struct("<dd")
_CHECKPOINT_V5 = struct.Struct(_CHECKPOINT_V4.format + _CHECKPOINT_V5_TAIL.format[1:])
_CHECKPOINT_V6_TAIL = struct.Struct("<dB")
_CHECKPOINT_V6 = struct.Struct(_CHECKPOINT_V5.format + _CHECKPOINT_V6_TAIL.format[1:])
_COPY_V6 = struct.Struct(f"<3d5d15d{K.FS_R_LOG_ODDS}d{K.IS_ORIGIN_ALONE}q")
_CHECKPOINT_V7_TAIL = struct.Struct("<dBB")
_CHECKPOINT_V7 = struct.Struct(_CHECKPOINT_V5.format + _CHECKPOINT_V7_TAIL.format[1:])
_COPY_V7 = struct.Struct(f"<3d5d15d{K.FS_R_LOG_ODDS}d{K.N_IS}q")
_CHECKPOINT_V8_TAIL = struct.Struct("<ddBB")
_CHECKPOINT = struct.Struct(_CHECKPOINT_V5.format + _CHECKPOINT_V8_TAIL.format[1:])
_COPY = struct.Struct(f"<3d5d15d{K.N_FS_FILTER}d{K.N_IS}q")
_NOISE_FS = (K.FS_R_ALPHA, K.FS_R_BETA)
_UPPER = np.triu_indices(5)
_FLAG_INITIALISED = 1
_FLAG_HEADING_KNOWN = 2
_FLAG_HAS_TIME = 4
# Shared by every filter built without a config (frozen, so sharing is safe): building one
# validates every field, a measurable share of an uplink's ingest when done per checkpoint.
_DEFAULT_CONFIG = FilterConfig()


class BadgeFilter:
    """One badge's EKF. Not thread-safe; one instance per badge, uplinks in badge-time order."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config if config is not None else _DEFAULT_CONFIG
        self._params = self.config.kernel_parameters()
        self._x = np.zeros((1, 5))
        self._p = np.zeros((1, 5, 5))
        self._fs = np.zeros((1, K.N_FS))
        self._is = np.zeros((1, K.N_IS), dtype=np.int64)

    # --- state -----------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        """False until the first usable fix."""
        return bool(self._is[0, K.IS_INITIALISED])

    @property
    def heading_known(self) -> bool:
        """False while initialised from fixes without a course only."""
        return bool(self._is[0, K.IS_HEADING_KNOWN])

    @property
    def time_s(self) -> float | None:
        """Badge time the state refers to (end of the last processed uplink)."""
        return float(self._fs[0, K.FS_TIME]) if self._is[0, K.IS_HAS_TIME] else None

    @property
    def x(self) -> npt.NDArray[np.float64]:
        """Copy of the state [N, E, psi, b_z, dK] (m, m, rad, rad/s, -)."""
        return self._x[0].copy()

    @property
    def P(self) -> npt.NDArray[np.float64]:  # noqa: N802 - the covariance is P in every text
        """Copy of the 5x5 state covariance."""
        return self._p[0].copy()

    # --- processing ------------------------------------------------------------------------
    def process(self, uplink: Uplink, frame: LocalFrame | None) -> FilterOutput:
        """Process one uplink (the next in badge time). ``frame`` may be None only while no fix
        was ever seen; a fix arriving without a frame is ignored with a warning."""
        flat, rows, has_fix = flat_one(uplink, frame, self.config)
        out = np.empty((5, rows))
        res = np.empty(5)
        K.run_one(self._x, self._p, self._fs, self._is, self._params, np.array(flat), out, res)
        n_points, gap_s, status, nis, withdrew = res.tolist()
        used = out[:, : int(n_points)]
        points = TrackPoints.trusted(used[0], used[1], used[2], used[3], used[4])
        t0 = float(uplink.t0)
        gaps = [Gap(t0 - gap_s, t0)] if gap_s > 0.0 else []
        fixes = []
        if has_fix:
            fixes.append(_fix_outcome(min(max(flat[K.FLAT_FIX + K.FIX_T], t0), flat[K.FLAT_END]),
                                      status, nis, withdrew))
            if status == K.FIX_REINITIALISED:
                _log_reinitialised(fixes[0])
        return FilterOutput(points=points, gaps=gaps, fixes=fixes)

    def process_many(self, uplinks: Sequence[Uplink], frame: LocalFrame | None) -> FilterOutput:
        """Process several uplinks of this badge in one kernel call (same result as one by one)."""
        packed = pack([uplinks], [frame], self.config)
        output = _run(self._x, self._p, self._fs, self._is, self._params, packed, False).output(0)
        for outcome in output.fixes:
            if outcome.reinitialised:
                _log_reinitialised(outcome)
        return output

    def _replay_with_history(
        self, uplinks: Sequence[Uplink], frame: LocalFrame | None
    ) -> tuple[TrackPoints, _History]:
        """Process uplinks recording what the RTS smoother needs, per output point."""
        packed = pack([uplinks], [frame], self.config)
        result = _run(self._x, self._p, self._fs, self._is, self._params, packed, True)
        return result.output(0).points, result.history(0)

    # --- checkpoint ------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """Compact checkpoint (334 bytes; 814 while a copy of the filter is carried, see
        ``fusion._kernel.run``). P is exactly symmetric, so its upper triangle suffices."""
        state = self._is[0]
        flags = (
            (_FLAG_INITIALISED if state[K.IS_INITIALISED] else 0)
            | (_FLAG_HEADING_KNOWN if state[K.IS_HEADING_KNOWN] else 0)
            | (_FLAG_HAS_TIME if state[K.IS_HAS_TIME] else 0)
        )
        carried = self._fs[0, K.FS_SH_ACTIVE] != 0.0
        data = _CHECKPOINT.pack(
            _CHECKPOINT_VERSION,
            flags,
            float(self._fs[0, K.FS_TIME]),
            float(self._fs[0, K.FS_GAP_SECONDS]),
            *self._x[0].tolist(),
            *self._p[0][_UPPER].tolist(),
            int(state[K.IS_STEPS]),
            int(state[K.IS_FIXES_USED]),
            int(state[K.IS_OUTLIERS]),
            int(state[K.IS_REINITS]),
            int(state[K.IS_GAPS]),
            int(state[K.IS_OVERLAPS]),
            int(state[K.IS_FIXES_SEEN]),
            min(int(state[K.IS_CONSECUTIVE]), 255),
            float(self._fs[0, K.FS_AMP_REF]),
            int(state[K.IS_ZARU_USED]),
            int(state[K.IS_ZARU_REJECTED]),
            int(state[K.IS_STYLE_CHANGES]),
            int(state[K.IS_COURSES_REJECTED]),
            min(int(state[K.IS_COURSE_CONSECUTIVE]), 255),
            *(float(self._fs[0, i]) for i in _NOISE_FS),
            *(float(self._fs[0, i]) for i in _BANK_FS),
            *(float(self._fs[0, i]) for i in _STAND_FS),
            float(self._fs[0, K.FS_LAST_FIX_T]),
            float(self._fs[0, K.FS_R_LOG_ODDS]),
            1 if state[K.IS_ORIGIN_ALONE] else 0,
            1 if carried else 0,
        )
        if not carried:
            return data
        fs = self._fs[0]
        copy_p = fs[K.FS_SH_P:K.FS_SH_P + 25].reshape(5, 5)
        return data + _COPY.pack(
            float(fs[K.FS_SH_COST_KEEP]),
            float(fs[K.FS_SH_COST_DROP]),
            float(fs[K.FS_SH_REJECTED]),
            *fs[K.FS_SH_X:K.FS_SH_X + 5].tolist(),
            *copy_p[_UPPER].tolist(),
            *fs[K.FS_SH_FS:K.FS_SH_FS + K.N_FS_FILTER].tolist(),
            *(int(v) for v in fs[K.FS_SH_IS:K.FS_SH_IS + K.N_IS].tolist()),
        )

    @classmethod
    def from_bytes(cls, data: bytes, config: FilterConfig | None = None) -> BadgeFilter:
        """Restore a checkpoint of ``to_bytes`` (this version or an older one); ValueError if it
        is not one."""
        if not data:
            raise ValueError("empty filter checkpoint")
        version = data[0]
        expected = {1: _CHECKPOINT_V1.size, 2: _CHECKPOINT_V2.size, 3: _CHECKPOINT_V3.size,
                    4: _CHECKPOINT_V4.size, 5: _CHECKPOINT_V5.size, 6: _CHECKPOINT_V6.size,
                    7: _CHECKPOINT_V7.size, _CHECKPOINT_VERSION: _CHECKPOINT.size}.get(version)
        if expected is None:
            raise ValueError(f"unknown filter checkpoint version {version}")
        copy_block = b""
        copy_struct = {6: _COPY_V6, 7: _COPY_V7}.get(version, _COPY)
        if version >= 6 and len(data) == expected + copy_struct.size:
            data, copy_block = data[:expected], data[expected:]
            if data[-1] != 1:
                raise ValueError("filter checkpoint: a copy without its flag")
        if len(data) != expected:
            raise ValueError(
                f"filter checkpoint of version {version} must be {expected} bytes, got {len(data)}"
            )
        nothing_learnt = (0.0, 0.0)
        no_style = (0.0,) * len(_BANK_FS)
        no_stand = (0.0,) * len(_STAND_FS)
        if version == 1:
            fields_ = (_CHECKPOINT_V1.unpack(data) + (0.0, 0, 0, 0, 0, 0) + nothing_learnt
                       + no_style + no_stand)
        elif version == 2:
            fields_ = _CHECKPOINT_V2.unpack(data) + nothing_learnt + no_style + no_stand
        elif version == 3:
            fields_ = _CHECKPOINT_V3.unpack(data) + no_style + no_stand
        elif version == 4:
            fields_ = _CHECKPOINT_V4.unpack(data) + no_stand
        elif version == 5:
            fields_ = _CHECKPOINT_V5.unpack(data)
        else:
            if version == 6:
                v6 = _CHECKPOINT_V6.unpack(data)
                fields_ = v6[:-1] + (None, 0) + v6[-1:]  # the origin confirmed
            elif version == 7:
                v7 = _CHECKPOINT_V7.unpack(data)
                fields_ = v7[:-2] + (None,) + v7[-2:]
            else:
                fields_ = _CHECKPOINT.unpack(data)
            if fields_[-1] == 1 and not copy_block:
                raise ValueError(f"filter checkpoint of version {version} with a copy must be "
                                 f"{expected + copy_struct.size} bytes, got {len(data)}")
        flags = fields_[1]
        self = cls(config)
        self._fs[0, K.FS_TIME] = fields_[2]
        self._fs[0, K.FS_GAP_SECONDS] = fields_[3]
        self._x[0] = fields_[4:9]
        upper = np.asarray(fields_[9:24])
        p = np.zeros((5, 5))
        p[_UPPER] = upper
        p.T[_UPPER] = upper
        self._p[0] = p
        state = self._is[0]
        state[K.IS_INITIALISED] = 1 if flags & _FLAG_INITIALISED else 0
        state[K.IS_HEADING_KNOWN] = 1 if flags & _FLAG_HEADING_KNOWN else 0
        state[K.IS_HAS_TIME] = 1 if flags & _FLAG_HAS_TIME else 0
        (
            state[K.IS_STEPS],
            state[K.IS_FIXES_USED],
            state[K.IS_OUTLIERS],
            state[K.IS_REINITS],
            state[K.IS_GAPS],
            state[K.IS_OVERLAPS],
            state[K.IS_FIXES_SEEN],
            state[K.IS_CONSECUTIVE],
        ) = fields_[24:32]
        self._fs[0, K.FS_AMP_REF] = fields_[32]
        (
            state[K.IS_ZARU_USED],
            state[K.IS_ZARU_REJECTED],
            state[K.IS_STYLE_CHANGES],
            state[K.IS_COURSES_REJECTED],
            state[K.IS_COURSE_CONSECUTIVE],
        ) = fields_[33:38]
        for i, value in zip(_NOISE_FS, fields_[38:40], strict=True):
            self._fs[0, i] = value
        bank_end = 40 + len(_BANK_FS)
        for i, value in zip(_BANK_FS, fields_[40:bank_end], strict=True):
            self._fs[0, i] = value
        stand_end = bank_end + len(_STAND_FS)
        for i, value in zip(_STAND_FS, fields_[bank_end:stand_end], strict=True):
            self._fs[0, i] = value
        if version >= 6:
            self._fs[0, K.FS_LAST_FIX_T] = fields_[stand_end]
            state[K.IS_ORIGIN_ALONE] = fields_[stand_end + 2]
        odds = fields_[stand_end + 1] if version >= 8 else None
        self._fs[0, K.FS_R_LOG_ODDS] = (
            _log_odds_of(self._fs[0], self.config) if odds is None else odds)
        if copy_block:
            block = copy_struct.unpack(copy_block)
            if version < 8:
                # the copy's log odds (the last of its float state) from its alpha and beta
                fs_end = 23 + K.FS_R_LOG_ODDS
                copy_fs = np.zeros(K.N_FS_FILTER)
                copy_fs[:K.FS_R_LOG_ODDS] = block[23:fs_end]
                copy_fs[K.FS_R_LOG_ODDS] = _log_odds_of(copy_fs, self.config)
                block = block[:23] + tuple(copy_fs.tolist()) + block[fs_end:]
            if version == 6:
                block = block + (0,)  # the copy's origin confirmed
            fs = self._fs[0]
            fs[K.FS_SH_ACTIVE] = 1.0
            fs[K.FS_SH_COST_KEEP], fs[K.FS_SH_COST_DROP], fs[K.FS_SH_REJECTED] = block[0:3]
            fs[K.FS_SH_X:K.FS_SH_X + 5] = block[3:8]
            copy_p = np.zeros((5, 5))
            copy_p[_UPPER] = block[8:23]
            copy_p.T[_UPPER] = block[8:23]
            fs[K.FS_SH_P:K.FS_SH_P + 25] = copy_p.reshape(25)
            fs_end = 23 + K.N_FS_FILTER
            fs[K.FS_SH_FS:K.FS_SH_FS + K.N_FS_FILTER] = block[23:fs_end]
            fs[K.FS_SH_IS:K.FS_SH_IS + K.N_IS] = block[fs_end:]
        return self

    def copy(self) -> BadgeFilter:
        return BadgeFilter.from_bytes(self.to_bytes(), self.config)

    def summary(self) -> dict[str, float | int | bool | None]:
        """JSON-safe snapshot for the API (no NaN: unknown values are None)."""
        state = self._is[0]
        x = self._x[0]
        p = self._p[0]
        ready = bool(state[K.IS_INITIALISED])
        return {
            "initialised": ready,
            "heading_known": bool(state[K.IS_HEADING_KNOWN]),
            "time_s": self.time_s,
            "heading_deg": math.degrees(float(x[2])) if ready else None,
            "heading_sigma_deg": math.degrees(math.sqrt(p[2, 2])) if ready else None,
            "gyro_bias_deg_s": math.degrees(x[3]) if ready else None,
            "gyro_bias_sigma_deg_s": math.degrees(math.sqrt(p[3, 3])) if ready else None,
            "step_constant_k": float(self.config.k_nominal - x[4]) if ready else None,
            "step_constant_sigma": math.sqrt(p[4, 4]) if ready else None,
            # RMS of the per-axis sigmas, and the 95 % circle the track reports.
            "sigma_position_m": math.sqrt(0.5 * (p[0, 0] + p[1, 1])) if ready else None,
            "accuracy_m": K.radius95(p[0, 0], p[0, 1], p[1, 1]) if ready else None,
            "outliers_rejected": int(state[K.IS_OUTLIERS]),
            "reinitialisations": int(state[K.IS_REINITS]),
            "gaps": int(state[K.IS_GAPS]),
            "gap_seconds": float(self._fs[0, K.FS_GAP_SECONDS]),
            "overlaps": int(state[K.IS_OVERLAPS]),
            "steps": int(state[K.IS_STEPS]),
            "fixes_used": int(state[K.IS_FIXES_USED]),
            "fixes_seen": int(state[K.IS_FIXES_SEEN]),
            "zero_rate_updates": int(state[K.IS_ZARU_USED]),
            "zero_rate_rejected": int(state[K.IS_ZARU_REJECTED]),
            "step_style_changes": int(state[K.IS_STYLE_CHANGES]),
            "courses_rejected": int(state[K.IS_COURSES_REJECTED]),
            # Noise learnt for this badge: a fix's true error / its reported hacc.
            "hacc_scale": math.sqrt(K.r_scale_of(self._fs[0], self._params)),
            "hacc_scale_evidence": K.r_scale_probability(self._fs[0], self._params),
            "hacc_scale_learnt": math.sqrt(K.r_scale_learnt(self._fs[0], self._params)),
        }


def _log_odds_of(fs: npt.NDArray[np.float64], config: FilterConfig) -> float:
    """The log odds of the learnt R scale against the prior one that a float state's alpha and
    beta imply, for a checkpoint written before the odds were kept: the closed-form Bayes factor
    of the inverse-gamma posterior IG(alpha, beta) against the prior IG(n0, n0 s0) it grew from,
    as if nothing had been forgotten (with ``noise_forgetting`` 1 it is the odds the kernel keeps,
    fix by fix; tested). 0 (even) where nothing was learnt."""
    alpha, beta = float(fs[K.FS_R_ALPHA]), float(fs[K.FS_R_BETA])
    if alpha <= 0.0 or beta <= 0.0:
        return 0.0
    s0 = config.hacc_scale**2
    alpha0 = config.noise_prior_fixes
    beta0 = alpha0 * s0
    return (alpha0 * math.log(beta0) - math.lgamma(alpha0) + math.lgamma(alpha)
            - alpha * math.log(beta) + (alpha - alpha0) * math.log(s0) + (beta - beta0) / s0)


def process_batch(
    filters: Sequence[BadgeFilter],
    uplinks: Sequence[Sequence[Uplink]],
    frames: LocalFrame | Sequence[LocalFrame | None] | None,
) -> list[FilterOutput]:
    """Process uplinks[i] (badge-time order) with filters[i], all badges in one kernel call.

    All filters must share one FilterConfig (the kernel takes one parameter vector). Results and
    final states are identical to calling ``filters[i].process`` uplink by uplink.
    """
    if len(filters) != len(uplinks):
        raise ValueError("one sequence of uplinks per filter")
    if not filters:
        return []
    config = filters[0].config
    if any(f.config != config for f in filters):
        raise ValueError("process_batch needs filters sharing one FilterConfig")
    frame_list: Sequence[LocalFrame | None]
    if frames is None or isinstance(frames, LocalFrame):
        frame_list = [frames] * len(filters)
    else:
        frame_list = frames
    packed = pack(uplinks, frame_list, config)
    X = np.concatenate([f._x for f in filters])
    P = np.concatenate([f._p for f in filters])
    FS = np.concatenate([f._fs for f in filters])
    IS = np.concatenate([f._is for f in filters])
    result = _run(X, P, FS, IS, filters[0]._params, packed, False)
    for i, f in enumerate(filters):
        f._x[0] = X[i]
        f._p[0] = P[i]
        f._fs[0] = FS[i]
        f._is[0] = IS[i]
    return [result.output(i) for i in range(len(filters))]
