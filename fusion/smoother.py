"""Fixed-interval Rauch-Tung-Striebel smoother for the badge EKF (stored tracks, ``smooth=true``).

The real-time filter jumps at every correction after a stretch of dead reckoning (the thesis saw
it at its last fix): the drift accumulated before the fix stays in the stored track. Smoothing
re-estimates every point from all fixes of the stretch, before and after it, which spreads the
correction backwards along the dead-reckoned path.

Method: replay the stretch from a checkpoint with history recording (``BadgeFilter`` writes, per
output point, x and P before and after that point's update and the transition Jacobian F over the
interval since the previous point: the product of the step Jacobians), then the RTS backward pass
for an EKF (Särkkä, *Bayesian Filtering and Smoothing*, 2013, eq. 9.5 with the EKF Jacobians):

    C_k   = P_k F_{k+1}^T (P^-_{k+1})^-1
    x^s_k = x_k + C_k (x^s_{k+1} - x^-_{k+1})            (heading difference wrapped)
    P^s_k = P_k + C_k (P^s_{k+1} - P^-_{k+1}) C_k^T

Where the filter state does not follow from its predecessor by the model (initialisation,
re-initialisation after outliers, first course), the chain is cut: points before the cut are
smoothed only from what precedes it. The backward pass is compiled (numba): a 24 h track of
~170,000 points smooths in well under a second.

Outliers in hindsight (``smooth`` = ``smooth_outliers(...).points``): the replay repeats the
real-time gate's decisions, and after long dead reckoning that gate can accept multipath (and
then reject the good fix after it). With the whole stretch known, every fix gets its deletion
statistic against the smoothed track, in closed form from the smoothed residual and P^s (de
Jong 1989; Harvey & Koopman 1992; ``_hindsight_statistics``); a candidate is confirmed by an
actual deletion (replay without it) and dropped if still beyond the chi-square threshold, or,
for a sparse fix whose deletion re-decides other fixes at the gate, if all the fixes are
explained better without it (``_cascade_favours_deletion``). No candidate, no re-run: a clean
track costs one replay and equals the plain RTS result exactly.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from fusion import _kernel as K
from fusion._pack import Packed, pack
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter, _run
from fusion.geodesy import LocalFrame
from fusion.track import TrackPoints
from fusion.uplink import Uplink

log = logging.getLogger(__name__)

__all__ = ["FixCheck", "SmoothedTrack", "smooth", "smooth_history", "smooth_outliers"]


@njit(cache=True)
def _unpack_upper(row, offset, out):
    c = offset
    for i in range(5):
        for j in range(i, 5):
            out[i, j] = row[c]
            out[j, i] = row[c]
            c += 1


@njit(cache=True)
def _store_position_block(ps, ps_pos, k):
    """The smoothed (P_NN, P_NE, P_EE, P_dKdK) of point k: the position block for the hindsight
    outlier test, the step constant's variance for the walked distance (``fusion.distance``)."""
    ps_pos[k, 0] = ps[0, 0]
    ps_pos[k, 1] = ps[0, 1]
    ps_pos[k, 2] = ps[1, 1]
    ps_pos[k, 3] = ps[4, 4]


@njit(cache=True)
def _cholesky_solve(A, B, L, out):
    """out = A^-1 B for symmetric positive definite 5x5 A (Cholesky); False if A is not PD."""
    for i in range(5):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not acc > 0.0:
                    return False
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    for col in range(B.shape[1]):
        # forward: L y = b
        for i in range(5):
            acc = B[i, col]
            for k in range(i):
                acc -= L[i, k] * out[k, col]
            out[i, col] = acc / L[i, i]
        # backward: L^T x = y
        for i in range(4, -1, -1):
            acc = out[i, col]
            for k in range(i + 1, 5):
                acc -= L[k, i] * out[k, col]
            out[i, col] = acc / L[i, i]
    return True


@njit(cache=True)
def _rts_backward(hx, hp, xs, accuracy, ps_pos):
    """Backward pass over the recorded history; writes smoothed states, 95 % radii and the
    smoothed position covariance (P^s_NN, P^s_NE, P^s_EE) and dK variance P^s_dKdK per point."""
    n = hx.shape[0]
    if n == 0:
        return
    ps = np.empty((5, 5))  # smoothed covariance of point k + 1, then k
    p_post = np.empty((5, 5))
    p_pred = np.empty((5, 5))
    fp = np.empty((5, 5))  # F_{k+1} P_k
    ct = np.empty((5, 5))  # C_k^T
    diff = np.empty((5, 5))
    tmp = np.empty((5, 5))
    L = np.zeros((5, 5))
    dx = np.empty(5)
    last = n - 1
    _unpack_upper(hp[last], K.HP_POST, ps)
    for i in range(5):
        xs[last, i] = hx[last, 5 + i]
    accuracy[last] = K.radius95(ps[0, 0], ps[0, 1], ps[1, 1])
    _store_position_block(ps, ps_pos, last)
    for k in range(n - 2, -1, -1):
        _unpack_upper(hp[k], K.HP_POST, p_post)
        ok = hx[k + 1, K.HX_BREAK] == 0.0
        if ok:
            _unpack_upper(hp[k + 1], K.HP_PRED, p_pred)
            # F P_k with F = I + the 7 recorded entries (see fusion._kernel.F_ENTRIES)
            f = hp[k + 1, K.HP_F:K.HP_F + 7]
            for j in range(5):
                p2 = p_post[2, j]
                p3 = p_post[3, j]
                p4 = p_post[4, j]
                fp[0, j] = p_post[0, j] + f[0] * p2 + f[1] * p3 + f[2] * p4
                fp[1, j] = p_post[1, j] + f[3] * p2 + f[4] * p3 + f[5] * p4
                fp[2, j] = p2 + f[6] * p3
                fp[3, j] = p3
                fp[4, j] = p4
            # P^-_{k+1} C_k^T = F P_k  (P^- and P_k symmetric)
            ok = _cholesky_solve(p_pred, fp, L, ct)
        if not ok:
            for i in range(5):
                xs[k, i] = hx[k, 5 + i]
                for j in range(5):
                    ps[i, j] = p_post[i, j]
            accuracy[k] = K.radius95(ps[0, 0], ps[0, 1], ps[1, 1])
            _store_position_block(ps, ps_pos, k)
            continue
        for i in range(5):
            dx[i] = xs[k + 1, i] - hx[k + 1, i]
        dx[2] = K.wrap_pi(dx[2])
        for i in range(5):
            acc = hx[k, 5 + i]
            for j in range(5):
                acc += ct[j, i] * dx[j]
            xs[k, i] = acc
        xs[k, 2] = K.wrap_2pi(xs[k, 2])
        for i in range(5):
            for j in range(5):
                diff[i, j] = ps[i, j] - p_pred[i, j]
        # tmp = C diff ; ps = P_k + tmp C^T
        for i in range(5):
            for j in range(5):
                acc = 0.0
                for m in range(5):
                    acc += ct[m, i] * diff[m, j]
                tmp[i, j] = acc
        for i in range(5):
            for j in range(i, 5):
                acc = p_post[i, j]
                for m in range(5):
                    acc += tmp[i, m] * ct[m, j]
                ps[i, j] = acc
                ps[j, i] = acc
        accuracy[k] = K.radius95(ps[0, 0], ps[0, 1], ps[1, 1])
        _store_position_block(ps, ps_pos, k)


def _rts(
    hx: npt.NDArray[np.float64], hp: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(smoothed states (n, 5), 95 % radii (n,), smoothed (P_NN, P_NE, P_EE, P_dKdK) (n, 4))."""
    n = hx.shape[0]
    xs = np.empty((n, 5))
    accuracy = np.empty(n)
    ps_pos = np.empty((n, 4))
    _rts_backward(np.ascontiguousarray(hx), np.ascontiguousarray(hp), xs, accuracy, ps_pos)
    return xs, accuracy, ps_pos


def _points(
    time_s: npt.NDArray[np.float64], xs: npt.NDArray[np.float64], accuracy: npt.NDArray[np.float64]
) -> TrackPoints:
    return TrackPoints(time_s.copy(), xs[:, 0].copy(), xs[:, 1].copy(), xs[:, 2].copy(), accuracy)


def smooth_history(
    points: TrackPoints, hx: npt.NDArray[np.float64], hp: npt.NDArray[np.float64]
) -> TrackPoints:
    """RTS-smooth a recorded replay (``points`` and its history rows, same length); no outlier
    decisions (those need the fixes: ``smooth``)."""
    xs, accuracy, _ = _rts(hx, hp)
    return _points(points.time_s, xs, accuracy)


# --- hindsight outlier decisions ---------------------------------------------------------------

#: A fix is an outlier in hindsight when its deletion statistic (chi-square with 2 dof if the fix
#: is good) exceeds the quantile of this probability, -2 ln(1 - p) = 18.42. Stricter than the
#: real-time gate (0.999, 13.82): dropping a good sparse fix is expensive (the dead reckoning on
#: both sides loses its anchor: one good fix at 17.9 dropped doubled a shift walk's p95), while
#: on bench/accuracy.py's walks the good applied fixes follow chi-square(2) closely (0.999
#: quantile 13-14, max 17.9 of 3,000) and multipath is 20-50 m.
OUTLIER_PROBABILITY = 0.9999
#: Masking: the applied fix just before a gate-rejected fix is tested when both statistics
#: exceed this quantile (5.99): the two disagree, and one of them is the outlier.
SUSPECT_PROBABILITY = 0.95
#: At most this many re-runs (replay + RTS pass without the fix under test). Nothing is re-run
#: while no fix is a candidate (``_next_candidate``); 0 = the plain RTS smoother over the
#: real-time decisions.
MAX_OUTLIER_ITERATIONS = 4
#: The deletion covariance R - H P^s H^T of an applied fix must keep at least this share of R on
#: its diagonal, or the statistic is not computed (NaN): a fix whose smoothed position is
#: (numerically) the fix itself has nothing else to be tested against.
_MIN_DELETION_SHARE = 1e-9
_DROPPED = -2.0  # fix status of a fix this module removed (not a kernel code)


@dataclass(frozen=True, slots=True)
class FixCheck:
    """The hindsight test of one fix, in the replay ``smooth_outliers`` kept.

    ``statistic``: the fix's deletion statistic against the smoothed track (chi-square, 2 dof,
    if the fix is good; ``_hindsight_statistics``), NaN when not computable; ``residual_m`` the
    length of its deletion residual. ``applied``: the fix produced a point in that replay
    (accepted, course dropped, initialising or re-initialising); otherwise the real-time gate
    rejected it (``nis`` its gate statistic) or, ``dropped``, this smoother removed it.
    """

    uplink_index: int  # index into the uplinks given to ``smooth_outliers``
    time_s: float  # the fix time as the filter applies it (clamped to its uplink)
    applied: bool
    dropped: bool
    nis: float  # the real-time gate's statistic (0 for the initialising, NaN for a dropped fix)
    statistic: float
    residual_m: float


@dataclass(frozen=True)
class SmoothedTrack:
    """``smooth_outliers``' result: the smoothed points of the replay kept, the uplinks whose fix
    was removed (in removal order), the hindsight test of every fix and the re-runs made.

    Per point also the smoothed step constant K - dK^s and its sigma sqrt(P^s_dKdK), and per
    uplink the number of points its replay wrote: what ``fusion.distance`` needs to give every
    step the step length the whole stretch reveals (the hindsight walked distance).
    """

    points: TrackPoints
    dropped: tuple[int, ...]
    fixes: tuple[FixCheck, ...]
    reruns: int
    step_constant: npt.NDArray[np.float64]
    step_constant_sigma: npt.NDArray[np.float64]
    points_per_uplink: npt.NDArray[np.intp]
    #: per point: step-style changes the filter had detected (one count = one visit of a style,
    #: fusion._kernel.HX_STYLE_CHANGES)
    style_changes: npt.NDArray[np.float64]


@dataclass
class _Fixes:
    """The usable fixes of the uplinks, as packed (index = packed fix index)."""

    uplink: npt.NDArray[np.intp]  # uplink index of each fix
    time_s: npt.NDArray[np.float64]  # clamped to the uplink, as the kernel applies it
    ne_m: npt.NDArray[np.float64]  # (fixes, 2) position in the local frame
    r_m2: npt.NDArray[np.float64]  # per-axis variance R_pos (floors applied)


@dataclass
class _Replay:
    """One replay with history, RTS-smoothed, with what the kernel did with each fix."""

    time_s: npt.NDArray[np.float64]
    xs: npt.NDArray[np.float64]
    accuracy: npt.NDArray[np.float64]
    ps_pos: npt.NDArray[np.float64]  # smoothed (P_NN, P_NE, P_EE, P_dKdK) per point, m^2 / -
    status: npt.NDArray[np.float64]  # per fix: kernel FIX_* code, or _DROPPED
    nis: npt.NDArray[np.float64]
    r_m2: npt.NDArray[np.float64]  # per fix: the position variance it was applied with
    r_test_m2: npt.NDArray[np.float64]  # per fix: the variance it is tested with (end scale)
    points_per_uplink: npt.NDArray[np.intp]
    k_nominal: float
    style_changes: npt.NDArray[np.float64]
    # fixes the real-time filter applied and later withdrew (took for outliers) in this replay
    withdrawn: list[int]


def _packed_fixes(packed: Packed) -> _Fixes:
    up_fix = packed.up_i[:-1, K.UI_FIX]
    uplink = np.flatnonzero(up_fix >= 0)
    fix = packed.fix[up_fix[uplink]]  # pack numbers the fixes in uplink order: the identity
    time_s = np.minimum(np.maximum(fix[:, K.FIX_T], packed.up_f[uplink, K.UP_T0]),
                        packed.up_f[uplink, K.UP_END])
    return _Fixes(uplink, time_s, fix[:, K.FIX_N:K.FIX_E + 1], fix[:, K.FIX_RPOS])


def _replay(
    state: bytes | None, config: FilterConfig | None, packed: Packed, fixes: _Fixes,
    dropped: Sequence[int],
) -> _Replay:
    """Replay with history from a fresh copy of the checkpoint, the ``dropped`` fixes removed,
    and RTS-smooth it.

    Removing a fix at the packing level (its uplink's fix index set to -1) is exactly the
    replay of that uplink with ``fix=None`` (the kernel only reaches a fix through that index;
    the one output row reserved for it stays unused), without packing the uplinks again. Same
    kernel call as ``BadgeFilter._replay_with_history``, which returns neither the fix
    outcomes nor the packed fixes this module needs.
    """
    flt = BadgeFilter(config) if state is None else BadgeFilter.from_bytes(state, config)
    up_i = packed.up_i
    if dropped:
        up_i = up_i.copy()
        up_i[fixes.uplink[list(dropped)], K.UI_FIX] = -1
    run = _run(flt._x, flt._p, flt._fs, flt._is, flt._params,
               dataclasses.replace(packed, up_i=up_i), True)
    history = run.history(0)
    time_s = run.out[K.OUT_T, run.rows(0)]
    xs, accuracy, ps_pos = _rts(history.hx, history.hp)
    status = run.fix_res[:, K.FR_STATUS].copy()
    nis = run.fix_res[:, K.FR_NIS].copy()
    # The variance each fix was applied with, its hacc^2 times the R scale the badge had learnt
    # by then (C = R - H P^s H^T needs the R the replay used); the test itself uses r_test_m2.
    r_m2 = run.fix_res[:, K.FR_RPOS].copy()
    status[list(dropped)] = _DROPPED  # never processed: fix_res holds garbage there
    nis[list(dropped)] = math.nan
    r_m2[list(dropped)] = fixes.r_m2[list(dropped)] * flt.config.hacc_scale**2
    # The run leaves the filter at the end of the stretch: its R scale is learnt from every fix.
    r_test_m2 = fixes.r_m2 * K.r_scale_of(flt._fs[0], flt._params)
    points_per_uplink = run.up_res[:, K.UR_NPTS].astype(np.intp)
    withdrew = run.fix_res[:, K.FR_WITHDREW].copy()
    withdrew[list(dropped)] = -1.0
    withdrawn = sorted(int(c) for c in withdrew[withdrew >= 0.0].tolist())
    return _Replay(time_s, xs, accuracy, ps_pos, status, nis, r_m2, r_test_m2, points_per_uplink,
                   flt.config.k_nominal, history.hx[:, K.HX_STYLE_CHANGES].copy(), withdrawn)


def _applied(status: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    return (status != float(K.FIX_REJECTED)) & (status != _DROPPED)


def _hindsight_statistics(
    replay: _Replay, fixes: _Fixes
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per fix: (deletion statistic, length of the deletion residual in m); NaN: not computable.

    Position only (2 dof): multipath displaces the position; the course has model mismatch of
    its own (turn lag, the protocol's even spread of a turn) and its own real-time handling
    (dropped at the gate), and a third degree of freedom would only dilute a position error.

    Applied fix (it has a point k: the last point at or before the fix time; points at the same
    time are joined by zero-length intervals and share x^s and P^s): the smoothed residual
    e = z - H x^s_k with Var(e) = C = R - H P^s_k H^T, the smoothed measurement disturbance of
    de Jong (1989, "Smoothing and interpolation with the state-space model", JASA 84:1085-1088)
    whose standardisation Harvey & Koopman (1992, "Diagnostic checking of unobserved-components
    time series models", JBES 10:377-389) call the auxiliary residual. In a linear Gaussian
    model, with M = H P^s_(-k) H^T the covariance of the smoothed estimate from all the other
    data, e = R (M + R)^-1 d and C = R (M + R)^-1 R for the deletion residual
    d = z - H x^s_(-k); hence e^T C^-1 e = d^T (M + R)^-1 d, chi-square with 2 dof when the fix
    is good whatever the real-time gate saw, and d = R C^-1 e.

    Fix without a point (rejected by the gate, or dropped): the smoothed track never saw it, so
    its deletion residual is the prediction residual d = z - H x^s_k at the last point before it
    (the model position at the fix time: only time passes in between), Var(d) = R + H P^s_k H^T.

    The R of the test is the fix's hacc^2 times the R scale learnt by the end of the stretch
    (``_Replay.r_test_m2``), not the scale it was applied with: the smoother has hindsight of
    the noise too, and a fix applied while the scale was still its prior (the first fixes of a
    walk) is otherwise judged with a variance the badge's later fixes disown. d and M follow
    from the replay's own R (R_u, what P^s was computed with): d = R_u C^-1 e and
    M + R_u = R_u C^-1 R_u, so Var(d) = R_u C^-1 R_u + R - R_u; R = R_u gives e^T C^-1 e.
    """
    n_fix = fixes.uplink.shape[0]
    statistic = np.full(n_fix, np.nan)
    residual_m = np.full(n_fix, np.nan)
    if n_fix == 0 or replay.time_s.size == 0:
        return statistic, residual_m
    applied = _applied(replay.status)
    k = np.searchsorted(replay.time_s, fixes.time_s, side="right") - 1
    has_point = k >= 0
    k = np.maximum(k, 0)
    e_n = fixes.ne_m[:, 0] - replay.xs[k, 0]
    e_e = fixes.ne_m[:, 1] - replay.xs[k, 1]
    sign = np.where(applied, -1.0, 1.0)
    r_u = replay.r_m2
    r = replay.r_test_m2
    c_nn = r_u + sign * replay.ps_pos[k, 0]
    c_ne = sign * replay.ps_pos[k, 1]
    c_ee = r_u + sign * replay.ps_pos[k, 2]
    det = c_nn * c_ee - c_ne * c_ne
    floor = _MIN_DELETION_SHARE * r_u
    ok = has_point & (c_nn > floor) & (c_ee > floor) & (det > floor * floor)
    with np.errstate(divide="ignore", invalid="ignore"):
        # applied: d = R_u C^-1 e, Var(d) = R_u^2 C^-1 + (R - R_u) I; otherwise d = e and
        # Var(d) = R + H P^s H^T
        d_n = np.where(applied, r_u * (c_ee * e_n - c_ne * e_e) / det, e_n)
        d_e = np.where(applied, r_u * (c_nn * e_e - c_ne * e_n) / det, e_e)
        v_nn = np.where(applied, r_u * r_u * c_ee / det + (r - r_u), r + replay.ps_pos[k, 0])
        v_ne = np.where(applied, -r_u * r_u * c_ne / det, replay.ps_pos[k, 1])
        v_ee = np.where(applied, r_u * r_u * c_nn / det + (r - r_u), r + replay.ps_pos[k, 2])
        v_det = v_nn * v_ee - v_ne * v_ne
        quadratic = (v_ee * d_n * d_n - 2.0 * v_ne * d_n * d_e + v_nn * d_e * d_e) / v_det
    ok &= v_det > 0.0
    statistic[ok] = quadratic[ok]
    residual_m[ok] = np.hypot(d_n, d_e)[ok]
    return statistic, residual_m


def _next_candidate(
    replay: _Replay, statistic: npt.NDArray[np.float64], threshold: float, suspect: float,
    tested: set[int],
) -> int | None:
    """The next fix to test by deletion (each at most once), or None; screened by the
    closed-form statistics, most evident first.

    1. Applied fixes beyond ``threshold``, largest statistic first.
    2. Masking: the applied fix just before a gate-rejected fix, when both are suspect (beyond
       ``suspect``); largest rejected statistic first. Multipath after long dead reckoning
       passes the gate and pulls the track; the good fix after it fails the gate, and the
       track then disagrees with the rejected fix rather than with the outlier, so neither
       statistic need reach ``threshold`` (two outliers in a row agree with each other; one
       is shared between the outlier and the good fix the track was pulled away from). The
       applied fix just before it is the prior the gate judged it against; its deletion
       re-decides the rejected fix (a cascade, judged on all the fixes by
       ``_cascade_favours_deletion``), and rule 1 can then take another outlier. Requiring the
       rejected one beyond ``threshold`` missed the single outlier: shift `high` seeds 118 and
       65 (held-out) kept 39 m and 26 m of multipath, smoothed p95 28 and 14 m against the
       oracle-tuned 8 and 11 m (docs/fusion.md, "Outliers decided in hindsight").
    """
    applied = _applied(replay.status)
    known = ~np.isnan(statistic)
    beyond = np.flatnonzero(applied & known & (statistic > threshold))
    for i in beyond[np.argsort(-statistic[beyond], kind="stable")].tolist():
        if i not in tested:
            return int(i)
    rejected = replay.status == float(K.FIX_REJECTED)
    masked = np.flatnonzero(rejected & known & (statistic > suspect))
    applied_index = np.flatnonzero(applied)
    for j in masked[np.argsort(-statistic[masked], kind="stable")].tolist():
        before = applied_index[applied_index < j]
        if before.size:
            i = int(before[-1])
            if i not in tested and statistic[i] > suspect:
                return i
    return None


#: A fix is sparse when no other fix came within this many seconds before it: after minutes of
#: dead reckoning the gate's prior is wide enough for multipath to pass and pull the track, so
#: that deleting it re-decides the fixes after it (the cascade ``_cascade_favours_deletion``
#: judges). Dense fixes (1-5 s apart) are decided against a tight prior: the plain test.
SPARSE_FIX_GAP_S = 30.0


def _sparse(fixes: _Fixes, index: int) -> bool:
    return index > 0 and float(fixes.time_s[index] - fixes.time_s[index - 1]) > SPARSE_FIX_GAP_S


def _trimmed_cost(statistic: npt.NDArray[np.float64], threshold: float, exclude: int) -> float:
    """Sum over the fixes other than ``exclude`` of min(statistic, threshold): a fix beyond the
    threshold is explained as an outlier, at the threshold's cost (trimmed likelihood)."""
    values = np.delete(statistic, exclude)
    values = values[~np.isnan(values)]
    return float(np.minimum(values, threshold).sum())


def _cascade_favours_deletion(
    replay: _Replay, statistic: npt.NDArray[np.float64], rerun: _Replay,
    rerun_statistic: npt.NDArray[np.float64], candidate: int, threshold: float,
) -> bool:
    """When deleting the candidate changes the gate's decision on another fix, its own
    statistic after the deletion no longer answers whether it is an outlier: the re-run's track
    may be pulled by a fix the candidate had kept out. Compare the two explanations of all the
    fixes instead, each fix at min(statistic, threshold): the candidate good (its statistic in
    the replay with it) or an outlier (the threshold), the others as each replay sees them."""
    others = np.ones(statistic.shape[0], dtype=bool)
    others[candidate] = False
    if np.array_equal(replay.status[others], rerun.status[others]):
        return False
    keep_cost = float(statistic[candidate]) + _trimmed_cost(statistic, threshold, candidate)
    drop_cost = threshold + _trimmed_cost(rerun_statistic, threshold, candidate)
    return drop_cost < keep_cost


def _chi2_2dof_quantile(probability: float) -> float:
    """Quantile of chi-square with 2 dof (the exponential law): -2 ln(1 - p)."""
    return -2.0 * math.log1p(-probability)


def smooth_outliers(
    state: bytes | None,
    uplinks: Sequence[Uplink],
    frame: LocalFrame,
    config: FilterConfig | None = None,
    *,
    outlier_probability: float = OUTLIER_PROBABILITY,
    suspect_probability: float = SUSPECT_PROBABILITY,
    max_outlier_iterations: int = MAX_OUTLIER_ITERATIONS,
) -> SmoothedTrack:
    """``smooth`` with its outlier decisions: the fixes dropped and every fix's statistic.

    The real-time gate decides each fix against the prediction alone; after a long stretch of
    dead reckoning that prediction is wide, multipath can pass it, and the good fix after it
    then fails against the pulled estimate. The smoother sees the whole stretch. After the
    replay + RTS pass it computes every fix's deletion statistic in closed form
    (``_hindsight_statistics``) and picks a candidate (``_next_candidate``). Because the gate
    makes the replay depend non-linearly on its fixes (removing one re-decides the others), the
    test itself is exact: replay without the candidate (its uplink's fix removed), RTS-smooth,
    and compute its statistic against that track. It is dropped iff that statistic exceeds the
    chi-square (2 dof) quantile of ``outlier_probability``, or, when the candidate is sparse and
    the re-run changed the gate's decision on another fix, iff ``_cascade_favours_deletion``;
    the re-run then becomes the current replay, otherwise it is discarded. Each fix is tested
    at most once, with at most ``max_outlier_iterations`` re-runs in all. Deterministic (ties: the earliest fix).
    """
    if not 0.0 < outlier_probability < 1.0 or not 0.0 < suspect_probability < 1.0:
        raise ValueError("outlier_probability and suspect_probability must be in (0, 1)")
    if max_outlier_iterations < 0:
        raise ValueError("max_outlier_iterations must be >= 0")
    threshold = _chi2_2dof_quantile(outlier_probability)
    suspect = _chi2_2dof_quantile(suspect_probability)
    config = config if config is not None else FilterConfig()
    packed = pack([uplinks], [frame], config)
    fixes = _packed_fixes(packed)
    dropped: list[int] = []
    tested: set[int] = set()
    replay = _replay(state, config, packed, fixes, dropped)
    # Every replay after this one decides the fixes in hindsight alone, without the real-time
    # withdrawal (where none happened the two replays are the same). The fixes the real-time
    # filter withdrew (it continued from a copy without them, which cuts the chain there) are
    # dropped first (docs/fusion.md, "Withdrawing an accepted fix"); the plain RTS keeps the
    # real-time history and its cut.
    hindsight = dataclasses.replace(config, withdraw_min_gap_s=0.0)
    if max_outlier_iterations > 0 and replay.withdrawn:
        dropped.extend(replay.withdrawn)
        replay = _replay(state, hindsight, packed, fixes, dropped)
    statistic, residual = _hindsight_statistics(replay, fixes)
    reruns = 0
    while reruns < max_outlier_iterations:
        candidate = _next_candidate(replay, statistic, threshold, suspect, tested)
        if candidate is None:
            break
        tested.add(candidate)
        rerun = _replay(state, hindsight, packed, fixes, [*dropped, candidate])
        rerun_statistic, rerun_residual = _hindsight_statistics(rerun, fixes)
        reruns += 1
        outlier = bool(rerun_statistic[candidate] > threshold)  # NaN: False
        if not outlier and _sparse(fixes, candidate):
            outlier = _cascade_favours_deletion(replay, statistic, rerun, rerun_statistic, candidate,
                                                threshold)
        log.debug(
            "hindsight deletion test",
            extra={"fix_time_s": float(fixes.time_s[candidate]),
                   "screen": float(statistic[candidate]),
                   "deleted": float(rerun_statistic[candidate]),
                   "residual_m": float(rerun_residual[candidate]), "dropped": outlier},
        )
        if outlier:
            dropped.append(candidate)
            replay, statistic, residual = rerun, rerun_statistic, rerun_residual
    applied = _applied(replay.status)
    checks = tuple(
        FixCheck(uplink_index=u, time_s=t, applied=a, dropped=s == _DROPPED, nis=nis,
                 statistic=d, residual_m=m)
        for u, t, a, s, nis, d, m in zip(
            fixes.uplink.tolist(), fixes.time_s.tolist(), applied.tolist(),
            replay.status.tolist(), replay.nis.tolist(), statistic.tolist(), residual.tolist(),
            strict=True,
        )
    )
    return SmoothedTrack(
        points=_points(replay.time_s, replay.xs, replay.accuracy),
        dropped=tuple(int(fixes.uplink[i]) for i in dropped),
        fixes=checks,
        reruns=reruns,
        step_constant=replay.k_nominal - replay.xs[:, 4],
        step_constant_sigma=np.sqrt(np.maximum(replay.ps_pos[:, 3], 0.0)),
        points_per_uplink=replay.points_per_uplink,
        style_changes=replay.style_changes,
    )


def smooth(
    state: bytes | None,
    uplinks: Sequence[Uplink],
    frame: LocalFrame,
    config: FilterConfig | None = None,
    *,
    outlier_probability: float = OUTLIER_PROBABILITY,
    suspect_probability: float = SUSPECT_PROBABILITY,
    max_outlier_iterations: int = MAX_OUTLIER_ITERATIONS,
) -> TrackPoints:
    """Replay from checkpoint ``state`` (None = fresh filter) over ``uplinks`` (badge-time order)
    and return the RTS-smoothed points, outlier fixes decided in hindsight (``smooth_outliers``;
    ``max_outlier_iterations=0``: plain RTS over the real-time decisions).

    The points are those of the real-time replay of the uplinks *without the dropped fixes*:
    when none is dropped (the usual case), exactly the timestamps of the real-time points of the
    replay of ``uplinks``; a dropped fix removes its post-fix point, and a fix the real-time gate
    had rejected may pass in the re-run and add one. The last point equals the real-time one of
    the replay kept (nothing comes after it).
    """
    return smooth_outliers(
        state, uplinks, frame, config, outlier_probability=outlier_probability,
        suspect_probability=suspect_probability, max_outlier_iterations=max_outlier_iterations,
    ).points
