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
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from numba import njit

from fusion import _kernel as K
from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.track import TrackPoints
from fusion.uplink import Uplink

__all__ = ["smooth", "smooth_history"]


@njit(cache=True)
def _unpack_upper(row, offset, out):
    c = offset
    for i in range(5):
        for j in range(i, 5):
            out[i, j] = row[c]
            out[j, i] = row[c]
            c += 1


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
def _rts_backward(hx, hp, xs, accuracy):
    """Backward pass over the recorded history; writes smoothed states and 95 % radii."""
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


def smooth_history(
    points: TrackPoints, hx: npt.NDArray[np.float64], hp: npt.NDArray[np.float64]
) -> TrackPoints:
    """RTS-smooth a recorded replay (``points`` and its history rows, same length)."""
    n = len(points)
    xs = np.empty((n, 5))
    accuracy = np.empty(n)
    _rts_backward(np.ascontiguousarray(hx), np.ascontiguousarray(hp), xs, accuracy)
    return TrackPoints(points.time_s.copy(), xs[:, 0].copy(), xs[:, 1].copy(), xs[:, 2].copy(), accuracy)


def smooth(
    state: bytes | None,
    uplinks: Sequence[Uplink],
    frame: LocalFrame,
    config: FilterConfig | None = None,
) -> TrackPoints:
    """Replay from checkpoint ``state`` (None = fresh filter) over ``uplinks`` (badge-time order)
    and return the RTS-smoothed points: same timestamps as the real-time points of that replay;
    the last point equals the real-time one (nothing comes after it)."""
    flt = BadgeFilter(config) if state is None else BadgeFilter.from_bytes(state, config)
    points, history = flt._replay_with_history(uplinks, frame)
    return smooth_history(points, history.hx, history.hp)
