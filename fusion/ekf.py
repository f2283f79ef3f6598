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

import itertools
import logging
import math
import struct
from collections.abc import Callable, Sequence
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


# --- Checkpoint ------------------------------------------------------------------------------
# A checkpoint is the version byte, then that version's fields (``_LAYOUTS``), little-endian
# ``struct``, then, for versions that have one and only while it is carried, the copy of the filter
# of "Withdrawing an accepted fix" (``_copy_struct``). Each field is named once in ``_FIELDS``: its
# format, how it is read from a filter and written back, and its value in a checkpoint written
# before it existed. Adding a version: define its new fields (defaults included) in ``_FIELDS``,
# add its row to ``_LAYOUTS``, and raise ``_CHECKPOINT_VERSION``; older checkpoints keep loading
# by their own rows (tests/fusion/test_checkpoint_versions.py holds one of each, written by the
# code of its time: add the new version's with tests/fusion/data/make_old_checkpoints.py). A row
# keeps its copy's sizes as numbers: they are that version's, whatever the kernel's are later.
# docs/fusion.md ("Checkpoint") has the history in words:
# 1: flags, time, gap seconds, x, upper triangle of P, counters, consecutive rejections;
# 2: + the step-style reference A^(1/4), ZARU / style / dropped-course counters, consecutive
#    dropped courses (version 1 loads with no reference amplitude, the next walking segment sets
#    it, and zero counters);
# 3: + the noise learnt per badge (``fusion._kernel.learn_hacc_scale``; older: the prior);
# 4: + the step constant remembered per step style (``fusion._kernel.remember_style``, float32,
#    the precision the kernel stores them at; older: none remembered);
# 5: + the stand in progress (``fusion._kernel.update_zero_rate``; older: none, it restarts);
# 6: + the time of the last fix seen and whether a copy is carried, then the copy (its integer
#    state 16 entries; older: no copy, no last fix: the next fix counts as sparse);
# 7: the origin flag inserted before the copy flag, the copy's integer state 17 entries (older:
#    the origin confirmed: a badge with a checkpoint has been running on accepted fixes);
# 8: + the count of accepted fixes withdrawn, the copy's integer state 18 entries (older: 0;
#    their withdrawals, if any, stay counted in the outliers, where versions up to 7 put them);
#    the copy stored as its difference from the filter (``_COPY_HEAD``: 192 bytes and 8 per
#    entry of its float and integer state that differs, instead of 480);
# 9: + the log posterior odds of the learnt R scale against the prior one
#    (``fusion._kernel.update_scale_evidence``; double), the copy's float state 20 entries (older:
#    the odds their alpha and beta imply, ``_log_odds_of``, 0 where nothing was learnt; for the
#    filter and its copy alike; it depends on the config, so ``from_bytes`` sets it after the
#    restore: the rows' ``convert``, ``_odds_from_noise``).
_CHECKPOINT_VERSION = 9
_UPPER = np.triu_indices(5)
_UPPER_PAIRS = list(zip(*(ix.tolist() for ix in _UPPER), strict=True))
_FLAG_INITIALISED = 1
_FLAG_HEADING_KNOWN = 2
_FLAG_HAS_TIME = 4
_Values = tuple[float | int, ...]
# What a field reads and writes: one badge's x, the upper triangle of P, FS and IS, as Python
# lists (converted from and to the filter's arrays once per checkpoint).
_Lists = tuple[list[float], list[float], list[float], list[int]]


@dataclass(frozen=True, slots=True)
class _Field:
    """One checkpoint field: struct format, reader, writer, value(s) before it existed."""

    fmt: str
    get: Callable[[_Lists], _Values]
    put: Callable[[_Lists, _Values], None]
    default: _Values
    # where a plain field's values go: (2: FS, 3: IS; first index), read back by ``_Layout``
    # without calling ``put``
    target: tuple[int, int] | None = None
    count: int = field(init=False)  # values in the field

    def __post_init__(self) -> None:
        object.__setattr__(self, "count", struct.calcsize("<" + self.fmt) // struct.calcsize("<" + self.fmt[-1]))


def _is_field(index: int, fmt: str = "I") -> _Field:
    """An integer-state entry (a u8 saturates at 255: the consecutive counts)."""
    def put(a: _Lists, values: _Values) -> None:
        a[3][index] = int(values[0])

    if fmt == "B":
        return _Field(fmt, lambda a: (min(a[3][index], 255),), put, (0,), (3, index))
    return _Field(fmt, lambda a: (a[3][index],), put, (0,), (3, index))


def _fs_field(first: int, n: int = 1, fmt: str = "d") -> _Field:
    """n consecutive float-state entries."""
    def put(a: _Lists, values: _Values) -> None:
        a[2][first:first + n] = values

    return _Field(f"{n}{fmt}" if n > 1 else fmt, lambda a: tuple(a[2][first:first + n]), put, (0.0,) * n,
                  (2, first))


def _get_flags(a: _Lists) -> _Values:
    state = a[3]
    return ((_FLAG_INITIALISED if state[K.IS_INITIALISED] else 0)
            | (_FLAG_HEADING_KNOWN if state[K.IS_HEADING_KNOWN] else 0)
            | (_FLAG_HAS_TIME if state[K.IS_HAS_TIME] else 0),)


def _put_flags(a: _Lists, values: _Values) -> None:
    flags = int(values[0])
    a[3][K.IS_INITIALISED] = 1 if flags & _FLAG_INITIALISED else 0
    a[3][K.IS_HEADING_KNOWN] = 1 if flags & _FLAG_HEADING_KNOWN else 0
    a[3][K.IS_HAS_TIME] = 1 if flags & _FLAG_HAS_TIME else 0


def _put_x(a: _Lists, values: _Values) -> None:
    a[0][:] = values


def _put_p(a: _Lists, values: _Values) -> None:
    a[1][:] = values


def _put_carried(a: _Lists, values: _Values) -> None:
    """The copy flag (``from_bytes`` restores the copy from the block that follows)."""
    a[2][K.FS_SH_ACTIVE] = 1.0 if values[0] == 1 else 0.0


_FIELDS: dict[str, _Field] = {
    "flags": _Field("B", _get_flags, _put_flags, (0,)),
    "time": _fs_field(K.FS_TIME),
    "gap_seconds": _fs_field(K.FS_GAP_SECONDS),
    "x": _Field("5d", lambda a: tuple(a[0]), _put_x, (0.0,) * 5),
    "P": _Field("15d", lambda a: tuple(a[1]), _put_p, (0.0,) * 15),
    "steps": _is_field(K.IS_STEPS, "Q"),
    "fixes_used": _is_field(K.IS_FIXES_USED),
    "outliers": _is_field(K.IS_OUTLIERS),
    "reinitialisations": _is_field(K.IS_REINITS),
    "gaps": _is_field(K.IS_GAPS),
    "overlaps": _is_field(K.IS_OVERLAPS),
    "fixes_seen": _is_field(K.IS_FIXES_SEEN),
    "consecutive": _is_field(K.IS_CONSECUTIVE, "B"),
    "amp_ref": _fs_field(K.FS_AMP_REF),  # 0: none yet, the next walking segment sets it
    "zaru_used": _is_field(K.IS_ZARU_USED),
    "zaru_rejected": _is_field(K.IS_ZARU_REJECTED),
    "style_changes": _is_field(K.IS_STYLE_CHANGES),
    "courses_rejected": _is_field(K.IS_COURSES_REJECTED),
    "course_consecutive": _is_field(K.IS_COURSE_CONSECUTIVE, "B"),
    "noise": _fs_field(K.FS_R_ALPHA, 2),  # alpha, beta; 0: nothing learnt (the prior)
    "style_bank": _fs_field(K.FS_STYLE_BANK, K.STYLE_SLOTS * K.STYLE_SLOT_SIZE, "f"),
    "stand": _fs_field(K.FS_STAND_DPSI, 2),  # raw gyro integral, duration; 0: none
    "last_fix_t": _fs_field(K.FS_LAST_FIX_T),  # 0: the next fix counts as sparse
    "origin_alone": _is_field(K.IS_ORIGIN_ALONE, "B"),  # 0: the origin confirmed
    "fixes_withdrawn": _is_field(K.IS_WITHDRAWN),
    "r_log_odds": _fs_field(K.FS_R_LOG_ODDS),  # older versions: _odds_from_noise
    "copy_carried": _Field("B", lambda a: (1 if a[2][K.FS_SH_ACTIVE] != 0.0 else 0,), _put_carried, (0,)),
}
assert _FIELDS["stand"].count == 2 and _FIELDS["style_bank"].count == K.STYLE_SLOTS * K.STYLE_SLOT_SIZE


# Adjusts a restored older state (the filter's and any copy's) where a field's default is not
# enough: it may depend on the filter's config (versions before 9: ``_odds_from_noise``).
_Convert = Callable[[_Lists, FilterConfig], None]


class _Layout:
    """One checkpoint version: its fields in order, and the size of its copy's float and integer
    state (0: the version has no copy). A field the version lacks takes its default; ``convert``
    adjusts the state restored from an old version where that is not enough (``from_bytes``
    applies it once the copy is restored and the config known)."""

    def __init__(self, version: int, fields: tuple[str, ...], copy_fs: int = 0, copy_is: int = 0,
                 convert: _Convert | None = None, copy_delta: bool = False) -> None:
        self.version = version
        self.fields = [(name, _FIELDS[name]) for name in fields]
        self.struct = struct.Struct("<B" + "".join(f.fmt for _, f in self.fields))
        starts = list(itertools.accumulate((f.count for _, f in self.fields), initial=1))
        self._slices = [(name, f, slice(a, b))
                        for (name, f), a, b in zip(self.fields, starts, starts[1:], strict=False)]
        # plain fields as (index in the unpacked values, index in FS / IS); the others by put
        self._to_fs: list[tuple[int, int]] = []
        self._to_is: list[tuple[int, int]] = []
        self._special = []
        for _, f, part in self._slices:
            if f.target is None:
                self._special.append((f.put, part))
            else:
                to = self._to_fs if f.target[0] == 2 else self._to_is
                to.extend((part.start + i, f.target[1] + i) for i in range(f.count))
        # absent fields whose default is not the zeros of a new filter
        self._absent_set = [(f.put, f.default) for name, f in _FIELDS.items()
                            if name not in fields and any(f.default)]
        # the copy whole, or (``copy_delta``) its head and the entries of its float and integer
        # state that differ from the filter's (``_copy_delta``)
        self.copy = (_COPY_HEAD if copy_delta else _copy_struct(copy_fs, copy_is)) if copy_fs else None
        self.copy_fs: int = copy_fs
        self.copy_is: int = copy_is
        self.copy_delta = copy_delta
        self.copy_mask = ((1 << copy_fs) - 1) | (((1 << copy_is) - 1) << 32)
        assert copy_fs <= 32 and copy_is <= 32
        self.convert = convert

    def fields_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.fields)

    def restore(self, data: bytes) -> _Lists:
        """The state in a main block of this version (``struct.size`` bytes); the copy's entries
        0 but FS_SH_ACTIVE, its flag."""
        flat = self.struct.unpack(data)
        lists: _Lists = ([0.0] * 5, [0.0] * 15, [0.0] * K.N_FS, [0] * K.N_IS)
        fs, state = lists[2], lists[3]
        for src, dst in self._to_fs:
            fs[dst] = flat[src]
        for src, dst in self._to_is:
            state[dst] = flat[src]
        for put, part in self._special:
            put(lists, flat[part])
        for put, default in self._absent_set:
            put(lists, default)
        return lists


def _copy_struct(n_fs: int, n_is: int) -> struct.Struct:
    """The copy: the two explanations' costs and the rejections since its fix (3 doubles), its
    x, the upper triangle of its P, its float state (doubles) and its integer state (int64)."""
    return struct.Struct(f"<3d5d15d{n_fs}d{n_is}q")


# The copy from version 8: the same head, then a mask (u64; bit i: float-state entry i, bit
# 32 + i: integer-state entry i) of the entries of its float and integer state that differ (bit
# for bit) from the filter's as the checkpoint restores it, then those, doubles then int64. The
# copy is the filter without one fix, run on the same uplinks: it shares time, gaps, the stand,
# the step style and most counters; the learnt noise and the fix counters differ.
_COPY_HEAD = struct.Struct("<3d5d15dQ")


def _delta_struct(n_fs: int, n_is: int) -> struct.Struct:
    return struct.Struct(f"<{n_fs}d{n_is}q")


def _log_odds_of(fs: Sequence[float] | npt.NDArray[np.float64], config: FilterConfig) -> float:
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


def _odds_from_noise(lists: _Lists, config: FilterConfig) -> None:
    """Versions before 9 kept no log odds of the learnt R scale: the odds their alpha and beta
    imply, for the filter and its copy alike (0 where nothing was learnt)."""
    fs = lists[2]
    fs[K.FS_R_LOG_ODDS] = _log_odds_of(fs, config)
    if fs[K.FS_SH_ACTIVE] == 1.0:
        fs[K.FS_SH_FS + K.FS_R_LOG_ODDS] = _log_odds_of(fs[K.FS_SH_FS:K.FS_SH_FS + K.N_FS_FILTER], config)


_V1 = ("flags", "time", "gap_seconds", "x", "P", "steps", "fixes_used", "outliers", "reinitialisations",
       "gaps", "overlaps", "fixes_seen", "consecutive")
_V2 = _V1 + ("amp_ref", "zaru_used", "zaru_rejected", "style_changes", "courses_rejected", "course_consecutive")
_V5 = _V2 + ("noise", "style_bank", "stand")
_V7 = _V5 + ("last_fix_t", "origin_alone", "copy_carried")
_LAYOUTS = {layout.version: layout for layout in (
    _Layout(1, _V1, convert=_odds_from_noise),
    _Layout(2, _V2, convert=_odds_from_noise),
    _Layout(3, _V2 + ("noise",), convert=_odds_from_noise),
    _Layout(4, _V2 + ("noise", "style_bank"), convert=_odds_from_noise),
    _Layout(5, _V5, convert=_odds_from_noise),
    _Layout(6, _V5 + ("last_fix_t", "copy_carried"), copy_fs=19, copy_is=16, convert=_odds_from_noise),
    _Layout(7, _V7, copy_fs=19, copy_is=17, convert=_odds_from_noise),
    _Layout(8, _V7 + ("fixes_withdrawn",), copy_fs=19, copy_is=18, copy_delta=True, convert=_odds_from_noise),
    _Layout(9, _V7 + ("fixes_withdrawn", "r_log_odds"), copy_fs=20, copy_is=18, copy_delta=True),
)}
_CHECKPOINT = _LAYOUTS[_CHECKPOINT_VERSION]
# (rows keep their own sizes: a kernel state entry added since the current row needs a new row)
assert _CHECKPOINT.copy_fs == K.N_FS_FILTER and _CHECKPOINT.copy_is == K.N_IS, "a new checkpoint version"
assert K.FS_SH_X == K.FS_SH_COST_KEEP + 3  # the copy block's first 8 values, in one slice


def _restore_copy(lists: _Lists, block: bytes, layout: _Layout) -> None:
    """The carried copy of a checkpoint into ``lists`` (the filter restored from its main block)."""
    assert layout.copy is not None
    copy_fs: list[float]
    copy_is: list[float | int]
    if layout.copy_delta:
        if len(block) < _COPY_HEAD.size:
            raise ValueError(f"filter checkpoint of version {layout.version}: a copy of {len(block)} bytes")
        head = _COPY_HEAD.unpack_from(block)
        mask = head[23]
        if mask & ~layout.copy_mask:
            raise ValueError(f"filter checkpoint of version {layout.version}: copy mask {mask:#x}")
        fs_differs = [i for i in range(layout.copy_fs) if mask >> i & 1]
        is_differs = [i for i in range(layout.copy_is) if mask >> (32 + i) & 1]
        delta = _delta_struct(len(fs_differs), len(is_differs))
        if len(block) != _COPY_HEAD.size + delta.size:
            raise ValueError(f"filter checkpoint of version {layout.version}: its copy must be "
                             f"{_COPY_HEAD.size + delta.size} bytes, got {len(block)}")
        values = delta.unpack_from(block, _COPY_HEAD.size)
        copy_fs = lists[2][:layout.copy_fs]  # the filter's, but where the copy differs
        copy_is = list(lists[3][:layout.copy_is])
        for i, value in zip(fs_differs, values, strict=False):
            copy_fs[i] = value
        for i, value in zip(is_differs, values[len(fs_differs):], strict=True):
            copy_is[i] = value
    else:
        head = layout.copy.unpack(block)
        fs_end = 23 + layout.copy_fs
        copy_fs, copy_is = list(head[23:fs_end]), list(head[fs_end:])
    fs = lists[2]
    fs[K.FS_SH_COST_KEEP:K.FS_SH_X + 5] = head[0:8]  # 3 costs, x
    for (i, j), value in zip(_UPPER_PAIRS, head[8:23], strict=True):
        fs[K.FS_SH_P + 5 * i + j] = fs[K.FS_SH_P + 5 * j + i] = value
    # an older copy's float and integer states are prefixes of today's: the entries added since
    # keep their defaults (0; for the integer state, e.g. the origin flag: confirmed)
    fs[K.FS_SH_FS:K.FS_SH_FS + layout.copy_fs] = copy_fs
    fs[K.FS_SH_IS:K.FS_SH_IS + layout.copy_is] = copy_is


# Shared by every filter built without a config (frozen, so sharing is safe): building one
# validates every field, a measurable share of an uplink's ingest when done per checkpoint.
_DEFAULT_CONFIG = FilterConfig()
# Its kernel parameters, looked up once: ``kernel_parameters`` is cached by the config's hash,
# and hashing every field of a FilterConfig took most of a new filter's 3 us (once per uplink,
# in ``from_bytes``). The same shared array as that cache returns.
_DEFAULT_PARAMS = _DEFAULT_CONFIG.kernel_parameters()
# P's 25 entries (row-major) as indexes into its stored upper triangle: ``from_bytes`` builds P
# in one list (was an array and two fancy-index assignments).
_FULL_FROM_UPPER = [_UPPER_PAIRS.index((min(i, j), max(i, j))) for i in range(5) for j in range(5)]


class BadgeFilter:
    """One badge's EKF. Not thread-safe; one instance per badge, uplinks in badge-time order."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self._set_config(config)
        self._x = np.zeros((1, 5))
        self._p = np.zeros((1, 5, 5))
        self._fs = np.zeros((1, K.N_FS))
        self._is = np.zeros((1, K.N_IS), dtype=np.int64)

    def _set_config(self, config: FilterConfig | None) -> None:
        """The config (None: the shared default) and its kernel parameters."""
        self.config = config if config is not None else _DEFAULT_CONFIG
        self._params = _DEFAULT_PARAMS if config is None else config.kernel_parameters()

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
        """Compact checkpoint (338 bytes; while a copy of the filter is carried, see
        ``fusion._kernel.run``, 192 more and 8 per entry of its state that differs from the
        filter's: 570-602 on simulator walks). P is exactly symmetric, so its upper triangle
        suffices."""
        fs = self._fs[0].tolist()
        lists = (self._x[0].tolist(), self._p[0][_UPPER].tolist(), fs, self._is[0].tolist())
        values: list[float | int] = [_CHECKPOINT_VERSION]
        for _, f in _CHECKPOINT.fields:
            values.extend(f.get(lists))
        data = _CHECKPOINT.struct.pack(*values)
        if fs[K.FS_SH_ACTIVE] == 0.0:
            return data
        copy_p = self._fs[0, K.FS_SH_P:K.FS_SH_P + 25].reshape(5, 5)
        head = (fs[K.FS_SH_COST_KEEP], fs[K.FS_SH_COST_DROP], fs[K.FS_SH_REJECTED],
                *fs[K.FS_SH_X:K.FS_SH_X + 5], *copy_p[_UPPER].tolist())
        # against the filter as from_bytes restores it (some fields are stored narrower), bit
        # for bit (0.0 and -0.0 differ)
        restored = _CHECKPOINT.restore(data)
        copy_fs = fs[K.FS_SH_FS:K.FS_SH_FS + K.N_FS_FILTER]
        fs_differs = [i for i, (a, b) in enumerate(zip(copy_fs, restored[2], strict=False))
                      if a != b or (a == 0.0 and math.copysign(1.0, a) != math.copysign(1.0, b))]
        copy_is = [int(v) for v in fs[K.FS_SH_IS:K.FS_SH_IS + K.N_IS]]
        is_differs = [i for i, (a, b) in enumerate(zip(copy_is, restored[3], strict=True)) if a != b]
        mask = sum(1 << i for i in fs_differs) | sum(1 << (32 + i) for i in is_differs)
        return (data + _COPY_HEAD.pack(*head, mask)
                + _delta_struct(len(fs_differs), len(is_differs)).pack(
                    *(copy_fs[i] for i in fs_differs), *(copy_is[i] for i in is_differs)))

    @classmethod
    def from_bytes(cls, data: bytes, config: FilterConfig | None = None) -> BadgeFilter:
        """Restore a checkpoint of ``to_bytes`` (this version or an older one); ValueError if it
        is not one."""
        if not data:
            raise ValueError("empty filter checkpoint")
        version = data[0]
        layout = _LAYOUTS.get(version)
        if layout is None:
            raise ValueError(f"unknown filter checkpoint version {version}")
        size = layout.struct.size
        main, copy_block = data[:size], data[size:]
        if len(main) != size or (copy_block and (layout.copy is None or (
                not layout.copy_delta and len(copy_block) != layout.copy.size))):
            raise ValueError(f"filter checkpoint of version {version} must be {size} bytes, got {len(data)}")
        lists = layout.restore(main)
        carried = lists[2][K.FS_SH_ACTIVE] == 1.0
        if copy_block and not carried:
            if layout.copy_delta:
                raise ValueError(f"filter checkpoint of version {version} must be {size} bytes, got {len(data)}")
            raise ValueError("filter checkpoint: a copy without its flag")
        if carried and not copy_block:
            assert layout.copy is not None
            raise ValueError(f"filter checkpoint of version {version} with a copy must be "
                             f"{'at least ' if layout.copy_delta else ''}{size + layout.copy.size} bytes, "
                             f"got {len(data)}")
        if copy_block:
            _restore_copy(lists, copy_block, layout)
        self = cls.__new__(cls)
        self._set_config(config)
        if layout.convert is not None:
            layout.convert(lists, self.config)
        # The arrays a new filter has (C order, float64 and int64), built from the lists at once.
        upper = lists[1]
        self._x = np.array(lists[0], dtype=np.float64).reshape(1, 5)
        self._p = np.array([upper[k] for k in _FULL_FROM_UPPER], dtype=np.float64).reshape(1, 5, 5)
        self._fs = np.array(lists[2], dtype=np.float64).reshape(1, K.N_FS)
        self._is = np.array(lists[3], dtype=np.int64).reshape(1, K.N_IS)
        return self

    def copy(self) -> BadgeFilter:
        return BadgeFilter.from_bytes(self.to_bytes(), self.config)

    def summary(self) -> dict[str, float | int | bool | None]:
        """JSON-safe snapshot for the API (no NaN: unknown values are None)."""
        # Python lists: indexing a numpy array per entry (25 of them) cost more than the rest.
        state = self._is[0].tolist()
        x = self._x[0].tolist()
        p = self._p[0].tolist()
        fs = self._fs[0]
        ready = bool(state[K.IS_INITIALISED])
        return {
            "initialised": ready,
            "heading_known": bool(state[K.IS_HEADING_KNOWN]),
            "time_s": self.time_s,
            "heading_deg": math.degrees(x[2]) if ready else None,
            "heading_sigma_deg": math.degrees(math.sqrt(p[2][2])) if ready else None,
            "gyro_bias_deg_s": math.degrees(x[3]) if ready else None,
            "gyro_bias_sigma_deg_s": math.degrees(math.sqrt(p[3][3])) if ready else None,
            "step_constant_k": float(self.config.k_nominal - x[4]) if ready else None,
            "step_constant_sigma": math.sqrt(p[4][4]) if ready else None,
            # RMS of the per-axis sigmas, and the 95 % circle the track reports.
            "sigma_position_m": math.sqrt(0.5 * (p[0][0] + p[1][1])) if ready else None,
            "accuracy_m": K.radius95(p[0][0], p[0][1], p[1][1]) if ready else None,
            "outliers_rejected": int(state[K.IS_OUTLIERS]),  # by the gate, on arrival
            "fixes_withdrawn": int(state[K.IS_WITHDRAWN]),  # accepted, withdrawn later: not in the above
            "reinitialisations": int(state[K.IS_REINITS]),
            "gaps": int(state[K.IS_GAPS]),
            "gap_seconds": float(fs[K.FS_GAP_SECONDS]),
            "overlaps": int(state[K.IS_OVERLAPS]),
            "steps": int(state[K.IS_STEPS]),
            "fixes_used": int(state[K.IS_FIXES_USED]),
            "fixes_seen": int(state[K.IS_FIXES_SEEN]),
            "zero_rate_updates": int(state[K.IS_ZARU_USED]),
            "zero_rate_rejected": int(state[K.IS_ZARU_REJECTED]),
            "step_style_changes": int(state[K.IS_STYLE_CHANGES]),
            "courses_rejected": int(state[K.IS_COURSES_REJECTED]),
            # Noise learnt for this badge: a fix's true error / its reported hacc.
            "hacc_scale": math.sqrt(K.r_scale_of(fs, self._params)),
            "hacc_scale_evidence": K.r_scale_probability(fs, self._params),
            "hacc_scale_learnt": math.sqrt(K.r_scale_learnt(fs, self._params)),
        }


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
