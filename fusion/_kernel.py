"""Compiled EKF kernel: the FUSION.md model in closed form, for one or many badges.

Python (``fusion.ekf``) packs uplinks into arrays (``fusion._pack``) and calls ``run`` once per
badge history (replay, smoothing) or once for a whole fleet (batch replay), and ``run_one`` once
per uplink (real time). Everything per step happens here, with no allocation: the sparse Jacobian
F = I + E (E has only the entries dN/dpsi, dE/dpsi, dN/ddK, dE/ddK, dpsi/db_z) is applied to P by
row and column operations instead of dense 5x5 products, and P is kept exactly symmetric
(upper triangle computed, mirrored) so a checkpoint of its upper triangle restores bit-exactly.

State per badge (rows of the batch arrays):
  X[b]  = [N, E, psi, b_z, dK]           (m, m, rad in [0, 2pi), rad/s, -)
  P[b]  = 5x5 covariance
  FS[b] = float state, layout FS_*        IS[b] = integer state, layout IS_*
No fastmath: results must be bit-for-bit reproducible.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fusion import config as C

# Float state layout.
FS_TIME = 0  # badge time of the state (end of the last processed uplink), s
FS_GAP_SECONDS = 1  # total duration of detected gaps, s
FS_AMP_REF = 2  # reference A^(1/4) of the recent walking (step-style change), 0 = none yet
# Noise learnt per badge (see ``learn_hacc_scale``); 0 = nothing learnt yet (the prior).
FS_R_ALPHA = 3  # inverse-gamma shape of the R scale, in fixes (x 1/2 per axis)
FS_R_BETA = 4  # its scale parameter: R scale = beta / alpha
# Step constant remembered per step style (see ``remember_style``): STYLE_SLOTS slots of
# (A^(1/4) of the style, 0 = empty; its dK; the variance of that dK), stored at float32
# precision so that the checkpoint keeps them in 4 bytes each and still restores them exactly.
FS_STYLE_BANK = 5
STYLE_SLOTS = 4
STYLE_SLOT_SIZE = 3
SLOT_AMP4 = 0
SLOT_DK = 1
SLOT_VAR = 2
# The stand in progress (consecutive standing segments, across uplinks; see
# ``update_zero_rate``): its raw gyro integral, rad, and its duration, s (0: none).
FS_STAND_DPSI = FS_STYLE_BANK + STYLE_SLOTS * STYLE_SLOT_SIZE
FS_STAND_S = FS_STAND_DPSI + 1
# The evidence that the R scale differs from its prior (see ``update_scale_evidence``): the log
# posterior odds of "s learnt" (the inverse-gamma posterior above) against "s = the prior
# hacc_scale^2", 0 = even (nothing seen yet).
FS_R_LOG_ODDS = FS_STAND_S + 1
N_FS_FILTER = FS_R_LOG_ODDS + 1  # what one filter's processing reads and writes
# Withdrawing an accepted fix (see ``run``): the time of the last fix seen, then the copy of the
# filter without the last accepted sparse fix (x, P, its float state, its integer state stored as
# floats) and the two explanations' costs since that fix.
FS_LAST_FIX_T = N_FS_FILTER
FS_SH_ACTIVE = FS_LAST_FIX_T + 1  # 1: a copy is carried
FS_SH_COST_KEEP = FS_SH_ACTIVE + 1  # the fix good: its NIS + the trimmed costs of the fixes since
FS_SH_COST_DROP = FS_SH_COST_KEEP + 1  # the fix an outlier: the gate threshold + the copy's costs
FS_SH_REJECTED = FS_SH_COST_DROP + 1  # fixes the gate rejected since the fix
FS_SH_X = FS_SH_REJECTED + 1
FS_SH_P = FS_SH_X + 5
FS_SH_FS = FS_SH_P + 25
FS_SH_IS = FS_SH_FS + N_FS_FILTER
N_FS = FS_SH_IS + 18  # N_IS
# Integer state layout.
IS_INITIALISED = 0
IS_HEADING_KNOWN = 1
IS_HAS_TIME = 2
IS_STEPS = 3
IS_FIXES_USED = 4
IS_OUTLIERS = 5
IS_REINITS = 6
IS_GAPS = 7
IS_OVERLAPS = 8
IS_CONSECUTIVE = 9
IS_FIXES_SEEN = 10
IS_ZARU_USED = 11  # zero-angular-rate updates applied
IS_ZARU_REJECTED = 12  # standing segments and stands the ZARU gate rejected (turns in place)
IS_STYLE_CHANGES = 13  # step-style changes detected
IS_COURSES_REJECTED = 14  # courses dropped from fixes whose position passed the gate
IS_COURSE_CONSECUTIVE = 15  # courses dropped in a row (heading re-initialised after N)
# 1 while the position rests on its (re-)initialising fix alone: no fix accepted since (such an
# origin is replaced by the first fix that rejects it, ``reinit_after_rejections_of_origin``).
IS_ORIGIN_ALONE = 16
# accepted fixes withdrawn later as outliers (see ``run``); IS_OUTLIERS counts those the gate
# rejected on arrival, so the two never count one fix twice
IS_WITHDRAWN = 17
N_IS = 18
assert FS_SH_IS + N_IS == N_FS

# Fix outcome codes (fix_status).
FIX_NOT_PROCESSED = -1
FIX_ACCEPTED = 0
FIX_REJECTED = 1
FIX_REINITIALISED = 2
FIX_INITIALISED = 3
FIX_COURSE_REJECTED = 4  # position accepted, course failed its gate (dropped)

TWO_PI = 2.0 * math.pi

# 95 % radius of a zero-mean 2-D Gaussian, in units of the major-axis sigma, as a function of the
# axis ratio rho = sigma_minor / sigma_major on 65 evenly spaced points of [0, 1]. Computed with
# SciPy (quad + brentq, 1e-13) by integrating P(X1^2 + rho^2 X2^2 <= c^2) = 0.95; linear
# interpolation error < 3e-5 relative. rho = 0: 1.95996 (1-D 95 %), rho = 1: sqrt(-2 ln 0.05).
# tests/fusion/test_ekf_accuracy_radius.py re-derives it and checks it by Monte Carlo.
RADIUS95_TABLE = np.array([
    1.95996398454, 1.96002627505, 1.960213249801, 1.960525219125, 1.960962702493,
    1.961526431936, 1.962217356907, 1.963036650675, 1.96398571836, 1.965066206756,
    1.966280016124, 1.967629314186, 1.969116552623, 1.970744486425, 1.972516196568,
    1.974435116607, 1.976505063948, 1.978730276815, 1.981115458297, 1.983665829472,
    1.986387194657, 1.989286023528, 1.992369557142, 1.995645946402, 1.999124429798,
    2.002815549755, 2.006731393042, 2.010885823679, 2.015294662339, 2.019975760429,
    2.02494892329, 2.030235654702, 2.035858720286, 2.041841554486, 2.048207558928,
    2.054979354516, 2.062178053827, 2.06982261435, 2.077929319362, 2.086511414997,
    2.095578913081, 2.10513855242, 2.115193898537, 2.125745554005, 2.136791448441,
    2.148327177903, 2.160346366855, 2.172841030711, 2.185801922362, 2.199218851274,
    2.213080968259, 2.227377012704, 2.242095521794, 2.257225003264, 2.272754074425,
    2.288671570949, 2.30496662916, 2.321628745627, 2.338647817611, 2.356014167677,
    2.373718555391, 2.39175217866, 2.410106666933, 2.428774068102, 2.447746830681,
])


@njit(cache=True)
def radius95(p_nn: float, p_ne: float, p_ee: float) -> float:
    """Radius of the circle holding 95 % of N(0, [[p_nn, p_ne], [p_ne, p_ee]])."""
    half_trace = 0.5 * (p_nn + p_ee)
    half_diff = 0.5 * (p_nn - p_ee)
    root = math.sqrt(half_diff * half_diff + p_ne * p_ne)
    major = half_trace + root
    if major <= 0.0:
        return 0.0
    minor = max(half_trace - root, 0.0)
    rho = math.sqrt(minor / major)
    position = rho * (RADIUS95_TABLE.shape[0] - 1)
    index = min(int(position), RADIUS95_TABLE.shape[0] - 2)
    fraction = position - index
    factor = RADIUS95_TABLE[index] + fraction * (RADIUS95_TABLE[index + 1] - RADIUS95_TABLE[index])
    return math.sqrt(major) * factor


@njit(cache=True)
def wrap_2pi(angle: float) -> float:
    """Angle in [0, 2pi).

    The common case (one step's increment past 0 or 2pi) is one exact subtraction (Sterbenz) or
    the same addition Python's float % performs, so the result equals ``angle % 2pi`` bit for
    bit; anything else takes the general modulo.
    """
    if 0.0 <= angle < TWO_PI:
        return angle
    if TWO_PI <= angle < 2.0 * TWO_PI:
        return angle - TWO_PI
    wrapped = angle % TWO_PI
    if wrapped >= TWO_PI:  # -tiny % 2pi rounds to 2pi
        wrapped = 0.0
    return wrapped


@njit(cache=True)
def wrap_pi(angle: float) -> float:
    """Angle in (-pi, pi]."""
    wrapped = angle % TWO_PI  # [0, 2pi)
    if wrapped > math.pi:
        wrapped -= TWO_PI
    return wrapped


@njit(cache=True)
def _propagate_covariance(P, f02, f12, f04, f14, f23, q_pos, q_psi, q_bias, q_dk):
    """P <- F P F^T + Q for F = I + E (sparse, see module docstring); result exactly symmetric."""
    # Rows: M = F P (rows 0 and 1 use the old row 2, so they go first).
    for j in range(5):
        p2 = P[2, j]
        P[0, j] += f02 * p2 + f04 * P[4, j]
        P[1, j] += f12 * p2 + f14 * P[4, j]
        P[2, j] = p2 + f23 * P[3, j]
    # Columns: P' = M F^T.
    for i in range(5):
        m2 = P[i, 2]
        P[i, 0] += f02 * m2 + f04 * P[i, 4]
        P[i, 1] += f12 * m2 + f14 * P[i, 4]
        P[i, 2] = m2 + f23 * P[i, 3]
    for i in range(5):
        for j in range(i + 1, 5):
            P[j, i] = P[i, j]
    P[0, 0] += q_pos
    P[1, 1] += q_pos
    P[2, 2] += q_psi
    P[3, 3] += q_bias
    P[4, 4] += q_dk


@njit(cache=True)
def _accumulate_jacobian(Facc, f02, f12, f04, f14, f23):
    """Facc <- F Facc (transition Jacobian over a propagation interval, for the smoother)."""
    for j in range(5):
        a2 = Facc[2, j]
        Facc[0, j] += f02 * a2 + f04 * Facc[4, j]
        Facc[1, j] += f12 * a2 + f14 * Facc[4, j]
        Facc[2, j] = a2 + f23 * Facc[3, j]


@njit(cache=True)
def predict_step(x, P, amp4, dt_s, omega_rad_s, heading_known, prm, record, Facc, q_turn_m2=0.0):
    """One step: Weinberg length, position along the heading before the step, then heading.

    d = (K - dK) A^(1/4); N += d cos psi; E += d sin psi; psi += (omega - b_z) dt (FUSION.md).
    While no course was ever seen the heading is meaningless: the position then stays put and
    the step's length goes into the position variance isotropically (d^2/2 per axis, the
    covariance of a step in a uniformly random direction) instead of being linearised.
    ``q_turn_m2``: this step's share of the segment's turn-induced position variance (per axis,
    see ``turn_variance_per_step``).
    """
    psi = x[2]
    cos_psi = math.cos(psi)
    sin_psi = math.sin(psi)
    length = (prm[C.P_K] - x[4]) * amp4
    q_pos = prm[C.P_Q_POS_STEP] + prm[C.P_Q_POS_S] * dt_s + q_turn_m2
    if heading_known:
        f02 = -length * sin_psi
        f12 = length * cos_psi
        f04 = -amp4 * cos_psi
        f14 = -amp4 * sin_psi
        x[0] += length * cos_psi
        x[1] += length * sin_psi
    else:
        f02 = 0.0
        f12 = 0.0
        f04 = 0.0
        f14 = 0.0
        q_pos += 0.5 * length * length
    f23 = -dt_s
    x[2] = wrap_2pi(psi + (omega_rad_s - x[3]) * dt_s)
    _propagate_covariance(
        P, f02, f12, f04, f14, f23, q_pos,
        prm[C.P_Q_PSI_STEP] + prm[C.P_Q_PSI_S] * dt_s,
        prm[C.P_Q_BIAS_S] * dt_s,
        prm[C.P_Q_DK_STEP],
    )
    if record:
        _accumulate_jacobian(Facc, f02, f12, f04, f14, f23)


@njit(cache=True)
def predict_time(x, P, dt_s, omega_rad_s, prm, record, Facc):
    """Time passing without steps: heading integrates the gyro, noise grows with time."""
    if dt_s <= 0.0:
        return
    f23 = -dt_s
    x[2] = wrap_2pi(x[2] + (omega_rad_s - x[3]) * dt_s)
    q_pos = prm[C.P_Q_POS_S] * dt_s
    _propagate_covariance(
        P, 0.0, 0.0, 0.0, 0.0, f23, q_pos, prm[C.P_Q_PSI_S] * dt_s, prm[C.P_Q_BIAS_S] * dt_s, 0.0
    )
    if record:
        _accumulate_jacobian(Facc, 0.0, 0.0, 0.0, 0.0, f23)


@njit(cache=True)
def turn_variance_per_step(x, n_steps, amp4, dpsi_raw_rad, duration_s, prm):
    """Per-step share of the position variance protocol v1's even spreading of a segment's
    turn leaves unmodelled: (net turn * L)^2 / 12 per axis for a segment of length L = n d and
    net turn dpsi_raw - b_z D (the turn's position uniform within the segment: a sharp turn at
    fraction u of the segment moves the end sideways by L (1/2 - u) dpsi against the even
    spread, and Var(1/2 - u) = 1/12), spread evenly over the n steps."""
    net = dpsi_raw_rad - x[3] * duration_s
    length = (prm[C.P_K] - x[4]) * amp4
    return prm[C.P_TURN_SCALE] * net * net * n_steps * length * length / 12.0


@njit(cache=True)
def scalar_update(x, P, col, h, y, r, s):
    """A scalar measurement of one state, H = h e_col (innovation y, variance r, innovation
    variance s = h^2 P[col, col] + r), in Joseph form like the fix update:
    (I - K H) P (I - K H)^T + K r K^T with K = P H^T / s and (K H)[i, j] = K_i h [j == col].
    P stays exactly symmetric (upper triangle computed, mirrored)."""
    gain = np.empty(5)
    for i in range(5):
        gain[i] = P[i, col] * h / s
        x[i] += gain[i] * y
    x[2] = wrap_2pi(x[2])
    AP = np.empty((5, 5))
    for i in range(5):
        for j in range(5):
            AP[i, j] = P[i, j] - gain[i] * h * P[col, j]
    for i in range(5):
        for j in range(i, 5):
            value = AP[i, j] - AP[i, col] * h * gain[j] + gain[i] * r * gain[j]
            P[i, j] = value
            P[j, i] = value


@njit(cache=True)
def update_zero_rate(x, P, state, dpsi_raw_rad, duration_s, prm) -> bool:
    """Zero-angular-rate update for a whole stand of duration D (all its standing segments,
    applied when the wearer walks again; docs/fusion.md, "One update per stand").

    A standing wearer's raw gyro integral is b_z D plus the body's rotation in place, so
    z = dpsi_raw is a measurement of b_z with H = [0, 0, 0, D, 0] and R = sigma_rot^2 + the
    config's own heading noise over D + q_b D^3 / 3 (the integral over the stand of the bias
    random walk relative to its value at the end, which is what H measures). The body's sway
    does not accumulate, so sigma_rot is per stand, not per segment: the 1 s segments of a
    1 Hz phase carry together what one long segment does. The chi-square gate (1 dof) rejects
    stands in which the wearer turned in place (counted, state unchanged). Heading follows
    through P's psi-b_z cross term (the propagation over the stand used the old b_z);
    ``scalar_update``. Returns whether the update was applied.
    """
    h = duration_s
    y, r, s = _zero_rate_innovation(x, P, dpsi_raw_rad, h, prm)
    if not y * y <= prm[C.P_ZARU_GATE] * s:  # NIS = y^2 / s; also catches NaN
        state[IS_ZARU_REJECTED] += 1
        return False
    state[IS_ZARU_USED] += 1
    scalar_update(x, P, 3, h, y, r, s)
    return True


@njit(cache=True)
def _zero_rate_innovation(x, P, dpsi_raw_rad, duration_s, prm):
    """(y, R, S) of the zero-rate measurement over ``duration_s`` (``update_zero_rate``)."""
    h = duration_s
    y = dpsi_raw_rad - x[3] * h
    r = prm[C.P_ZARU_VAR] + prm[C.P_Q_PSI_S] * h + prm[C.P_Q_BIAS_S] * h * h * h / 3.0
    return y, r, h * h * P[3, 3] + r


@njit(cache=True)
def zero_rate_passes(x, P, dpsi_raw_rad, duration_s, prm) -> bool:
    """The ZARU gate of ``update_zero_rate``: is the raw gyro integral over ``duration_s`` a
    zero rate (NIS y^2 / s within the 1-dof gate; also False on NaN)? Each standing segment is
    tested alone before it joins the stand: one that fails is a turn in place, which ends the
    stand and is no part of one (fleet seed 79: a 21 deg turn in 0.3 s when walking off)."""
    y, _r, s = _zero_rate_innovation(x, P, dpsi_raw_rad, duration_s, prm)
    return y * y <= prm[C.P_ZARU_GATE] * s


@njit(cache=True)
def _take_stand(fs):
    """The stand so far (raw gyro integral rad, duration s), which ends here: reset to none."""
    dpsi_rad = fs[FS_STAND_DPSI]
    duration_s = fs[FS_STAND_S]
    fs[FS_STAND_DPSI] = 0.0
    fs[FS_STAND_S] = 0.0
    return dpsi_rad, duration_s


@njit(cache=True)
def track_step_style(x, P, state, fs, amp4, n_steps, initialised, prm):
    """Step-style change: compare a walking segment's mean A^(1/4) with the reference of the
    recent walking (fs[FS_AMP_REF]). A relative change beyond the threshold, on a segment of at
    least ``style_change_min_steps`` steps, is a new step style: dK gets process noise of
    sigma = min(gain * K * relative change, cap) and the reference restarts at the new amplitude; anything
    else moves the reference towards the segment (weight n / ``style_reference_steps``).

    With the style memory on, a change also stores the old style's dK (``remember_style``) and
    returns the slot remembered for the new amplitude (-1: none), which the caller applies as a
    measurement of dK (``recall_style``) at the segment's first step."""
    if amp4 <= 0.0:
        return -1
    ref = fs[FS_AMP_REF]
    if ref <= 0.0:
        fs[FS_AMP_REF] = amp4
        return -1
    relative = abs(amp4 / ref - 1.0)
    slot = -1
    if n_steps >= prm[C.P_STYLE_MIN_STEPS] and relative > prm[C.P_STYLE_THRESHOLD] \
            and prm[C.P_STYLE_SIGMA_PER_REL] > 0.0:
        if initialised:
            if prm[C.P_STYLE_MEMORY] != 0.0:
                remember_style(fs, ref, x[4], P[4, 4], prm)
                slot = _style_slot(fs, amp4, prm)
            sigma = min(prm[C.P_STYLE_SIGMA_PER_REL] * relative, prm[C.P_STYLE_MAX_SIGMA])
            P[4, 4] += sigma * sigma
            state[IS_STYLE_CHANGES] += 1
        fs[FS_AMP_REF] = amp4
        return slot
    fs[FS_AMP_REF] = ref + (amp4 - ref) * min(1.0, n_steps / prm[C.P_STYLE_REF_STEPS])
    return -1


@njit(cache=True)
def _style_slot(fs, amp4, prm):
    """The remembered style nearest to ``amp4`` within the style-change threshold, or -1."""
    best = -1
    best_rel = prm[C.P_STYLE_THRESHOLD]
    for i in range(STYLE_SLOTS):
        stored = fs[FS_STYLE_BANK + i * STYLE_SLOT_SIZE + SLOT_AMP4]
        if stored > 0.0:
            rel = abs(amp4 / stored - 1.0)
            if rel <= best_rel:
                best = i
                best_rel = rel
    return best


@njit(cache=True)
def remember_style(fs, amp4, dk, var_dk, prm):
    """Store the step constant of the style being left (its A^(1/4) ``amp4``, dK and its
    variance, at float32 precision): into the slot of that style if one is within the
    threshold, else an empty slot, else over the least certain one (largest variance)."""
    slot = _style_slot(fs, amp4, prm)
    if slot < 0:
        worst = -1.0
        for i in range(STYLE_SLOTS):
            base = FS_STYLE_BANK + i * STYLE_SLOT_SIZE
            if fs[base + SLOT_AMP4] <= 0.0:
                slot = i
                break
            if fs[base + SLOT_VAR] > worst:
                worst = fs[base + SLOT_VAR]
                slot = i
    base = FS_STYLE_BANK + slot * STYLE_SLOT_SIZE
    fs[base + SLOT_AMP4] = np.float32(amp4)
    fs[base + SLOT_DK] = np.float32(dk)
    fs[base + SLOT_VAR] = np.float32(var_dk)


@njit(cache=True)
def recall_style(x, P, fs, slot):
    """Back in a remembered style: its stored dK is a measurement of the current dK, z = dK_slot
    with R = its variance when stored, H = [0, 0, 0, 0, 1] (``scalar_update``).
    The stored estimate came from the fixes of an earlier visit, which the current dK (opened
    by the style change) no longer holds; the K of a style is taken as constant between visits
    (a drift allowance per step since the visit cost more than it gave, docs/fusion.md)."""
    base = FS_STYLE_BANK + slot * STYLE_SLOT_SIZE
    r = fs[base + SLOT_VAR]
    y = fs[base + SLOT_DK] - x[4]
    s = P[4, 4] + r
    if not s > 0.0:
        return
    scalar_update(x, P, 4, 1.0, y, r, s)


@njit(cache=True)
def _reset_rows(P, index, variance):
    for j in range(5):
        P[index, j] = 0.0
        P[j, index] = 0.0
    P[index, index] = variance


@njit(cache=True)
def inflate_gap(x, P, state, gap_s, prm) -> bool:
    """Lost uplinks: the wearer moved at most v_max * gap per axis and may have turned.

    If the heading sigma grows past half the "unknown" sigma (90 deg by default) the heading is
    declared lost: the filter stops linearising through it (as before the first course, see
    ``predict_step``) until a fix with a course re-acquires it.
    """
    bound = prm[C.P_VMAX] * gap_s
    P[0, 0] += bound * bound
    P[1, 1] += bound * bound
    P[2, 2] += (prm[C.P_Q_PSI_S] + prm[C.P_Q_PSI_GAP_S]) * gap_s
    P[3, 3] += prm[C.P_Q_BIAS_S] * gap_s
    if state[IS_HEADING_KNOWN] != 0 and P[2, 2] > 0.25 * prm[C.P_P0_PSI_UNKNOWN]:
        state[IS_HEADING_KNOWN] = 0
        _reset_rows(P, 2, prm[C.P_P0_PSI_UNKNOWN])
        return True
    return False


@njit(cache=True)
def _gate_statistic(P, y, r, m, Si):
    """NIS = y^T S^-1 y of the first m measurement rows (S = P[:m, :m] + diag(r)); fills Si."""
    S = np.empty((3, 3))
    for i in range(m):
        for j in range(m):
            S[i, j] = P[i, j]
        S[i, i] += r[i]
    for i in range(3):
        for j in range(3):
            Si[i, j] = 0.0
    if m == 2:
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        Si[0, 0] = S[1, 1] / det
        Si[1, 1] = S[0, 0] / det
        Si[0, 1] = -S[0, 1] / det
        Si[1, 0] = -S[1, 0] / det
    else:
        c00 = S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1]
        c01 = S[1, 2] * S[2, 0] - S[1, 0] * S[2, 2]
        c02 = S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]
        det = S[0, 0] * c00 + S[0, 1] * c01 + S[0, 2] * c02
        Si[0, 0] = c00 / det
        Si[1, 0] = c01 / det
        Si[2, 0] = c02 / det
        Si[0, 1] = (S[0, 2] * S[2, 1] - S[0, 1] * S[2, 2]) / det
        Si[1, 1] = (S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]) / det
        Si[2, 1] = (S[0, 1] * S[2, 0] - S[0, 0] * S[2, 1]) / det
        Si[0, 2] = (S[0, 1] * S[1, 2] - S[0, 2] * S[1, 1]) / det
        Si[1, 2] = (S[0, 2] * S[1, 0] - S[0, 0] * S[1, 2]) / det
        Si[2, 2] = (S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]) / det
    nis = 0.0
    for i in range(m):
        for j in range(m):
            nis += y[i] * Si[i, j] * y[j]
    return nis


@njit(cache=True)
def update_fix(x, P, state, z_n, z_e, z_psi, has_course, r_pos, r_psi, prm):
    """Gate, then update, re-initialise or reject one fix. Returns (status, nis, chain_break).

    H selects [N, E] or [N, E, psi]; the heading residual is wrapped to (-pi, pi]. P uses the
    Joseph form (I-KH) P (I-KH)^T + K R K^T (as FilterPy does; stable for any gain).
    A fix with a course that fails the 3-dof gate while its position passes the 2-dof gate is
    applied without its course (position and course errors are independent; a course taken in
    a turn, or against a drifted heading, must not throw a good position away). After
    ``reinit_after_rejections`` such courses in a row the heading is re-initialised on the
    course (as the position is after consecutive position rejections).
    """
    chain_break = False
    if has_course and state[IS_HEADING_KNOWN] == 0:
        # First course ever: take it as the heading (there is nothing to linearise about yet).
        x[2] = wrap_2pi(z_psi)
        _reset_rows(P, 2, r_psi)
        state[IS_HEADING_KNOWN] = 1
        has_course = False
        chain_break = True
    m = 3 if has_course else 2
    y = np.empty(3)
    y[0] = z_n - x[0]
    y[1] = z_e - x[1]
    y[2] = wrap_pi(z_psi - x[2]) if has_course else 0.0
    r = np.empty(3)
    r[0] = r_pos
    r[1] = r_pos
    r[2] = r_psi
    Si = np.zeros((3, 3))
    nis = _gate_statistic(P, y, r, m, Si)
    threshold = prm[C.P_GATE3] if m == 3 else prm[C.P_GATE2]
    course_dropped = False
    if m == 3 and not nis <= threshold:
        if _gate_statistic(P, y, r, 2, Si) <= prm[C.P_GATE_COURSE_DROP]:
            course_dropped = True
            m = 2
            state[IS_COURSES_REJECTED] += 1
            state[IS_COURSE_CONSECUTIVE] += 1
            if state[IS_COURSE_CONSECUTIVE] >= int(prm[C.P_REINIT_N]):
                # The heading disagrees with every recent course: restart it from this one.
                state[IS_COURSE_CONSECUTIVE] = 0
                x[2] = wrap_2pi(z_psi)
                _reset_rows(P, 2, r_psi)
                chain_break = True
    elif m == 3:
        state[IS_COURSE_CONSECUTIVE] = 0
    if not course_dropped and not nis <= threshold:  # also catches NaN
        state[IS_CONSECUTIVE] += 1
        # An origin no later fix has confirmed is one fix against the one rejecting it, and the
        # newer is no less credible: it replaces the origin (a multipath first fix is an
        # outlier, not the origin; docs/fusion.md "A multipath origin").
        needed = prm[C.P_REINIT_ORIGIN_N] if state[IS_ORIGIN_ALONE] != 0 else prm[C.P_REINIT_N]
        if state[IS_CONSECUTIVE] >= int(needed):
            # Stuck on a wrong position: restart position (and heading) from this fix.
            state[IS_CONSECUTIVE] = 0
            state[IS_ORIGIN_ALONE] = 1
            state[IS_REINITS] += 1
            state[IS_FIXES_USED] += 1
            x[0] = z_n
            x[1] = z_e
            _reset_rows(P, 0, r_pos)
            _reset_rows(P, 1, r_pos)
            if has_course:
                x[2] = wrap_2pi(z_psi)
                _reset_rows(P, 2, r_psi)
            return FIX_REINITIALISED, nis, True
        state[IS_OUTLIERS] += 1
        return FIX_REJECTED, nis, chain_break
    if not course_dropped:
        # Only a fix that agrees in everything it measured ends a run of rejections: a position
        # that passes with its course dropped does not say the heading is right, and the track
        # drifts off again on it (held-out fleet seed 74, docs/fusion.md "Gate").
        state[IS_CONSECUTIVE] = 0
    state[IS_ORIGIN_ALONE] = 0  # its position agreed with the origin: confirmed
    state[IS_FIXES_USED] += 1
    # K = P H^T S^-1 (5 x m); x += K y.
    K = np.zeros((5, 3))
    for i in range(5):
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += P[i, k] * Si[k, j]
            K[i, j] = acc
    for i in range(5):
        acc = 0.0
        for j in range(m):
            acc += K[i, j] * y[j]
        x[i] += acc
    x[2] = wrap_2pi(x[2])
    # Joseph form with A = I - K H.
    A = np.eye(5)
    for i in range(5):
        for j in range(m):
            A[i, j] -= K[i, j]
    AP = np.empty((5, 5))
    for i in range(5):
        for j in range(5):
            acc = 0.0
            for k in range(5):
                acc += A[i, k] * P[k, j]
            AP[i, j] = acc
    for i in range(5):
        for j in range(i, 5):
            acc = 0.0
            for k in range(5):
                acc += AP[i, k] * A[j, k]
            for k in range(m):
                acc += K[i, k] * r[k] * K[j, k]
            P[i, j] = acc
            P[j, i] = acc
    return (FIX_COURSE_REJECTED if course_dropped else FIX_ACCEPTED), nis, chain_break


@njit(cache=True)
def initialise(x, P, state, z_n, z_e, z_psi, has_course, r_pos, r_psi, prm):
    """First usable fix: x0 = [N, E, course or 0, 0, 0], P0 from the fix and config."""
    x[0] = z_n
    x[1] = z_e
    x[2] = wrap_2pi(z_psi) if has_course else 0.0
    x[3] = 0.0
    x[4] = 0.0
    for i in range(5):
        for j in range(5):
            P[i, j] = 0.0
    P[0, 0] = r_pos
    P[1, 1] = r_pos
    P[2, 2] = r_psi if has_course else prm[C.P_P0_PSI_UNKNOWN]
    P[3, 3] = prm[C.P_P0_BIAS]
    P[4, 4] = prm[C.P_P0_DK]
    state[IS_INITIALISED] = 1
    state[IS_HEADING_KNOWN] = 1 if has_course else 0
    state[IS_CONSECUTIVE] = 0
    state[IS_ORIGIN_ALONE] = 1
    state[IS_FIXES_USED] += 1


# Packed input/output column layouts (see fusion._pack).
UP_T0 = 0  # up_f columns
UP_END = 1
UI_SEG = 0  # up_i columns: first segment, fix index (-1 none), first output row
UI_FIX = 1
UI_OUT = 2
SEG_STEPS = 0  # seg columns
SEG_DUR = 1
SEG_AMP4 = 2
SEG_DPSI = 3
FIX_T = 0  # fix columns
FIX_N = 1
FIX_E = 2
FIX_PSI = 3
FIX_COURSE = 4  # 1.0 = course given
FIX_RPOS = 5
FIX_RPSI = 6
N_FIX_COLS = 7
OUT_T = 0  # out rows
OUT_N = 1
OUT_E = 2
OUT_PSI = 3
OUT_ACC = 4
UR_NPTS = 0  # up_res columns
UR_GAP = 1
FR_STATUS = 0  # fix_res columns
FR_NIS = 1
FR_RPOS = 2  # the position variance the fix was applied with (its hacc^2 times the R scale)
# applied after withdrawing an earlier accepted fix: that fix's index in this run, or
# WITHDREW_EARLIER (a fix of an earlier run); -1: nothing withdrawn
FR_WITHDREW = 3
WITHDREW_EARLIER = -2.0
N_FR = 4
HX_BREAK = 10  # hx columns: x_pred 0..4, x_post 5..9, chain break flag 10
# ... then the step-style changes detected so far (a visit of one style is a run of points with
# one count): what fusion.distance needs to give the steps of every visit of a style the step
# constant of that style.
HX_STYLE_CHANGES = 11
N_HX = 12
# hp columns: upper triangles (row-major, i <= j) of P_pred and P_post, then the 7 entries of the
# interval's transition Jacobian that can differ from the identity (a product of step Jacobians
# I + E keeps rows 3, 4 and the diagonal of the identity, row 2 gains only (2, 3), rows 0 and 1
# only columns 2..4).
HP_PRED = 0
HP_POST = 15
HP_F = 30
N_HP = 37
F_ENTRIES = ((0, 2), (0, 3), (0, 4), (1, 2), (1, 3), (1, 4), (2, 3))


@njit(cache=True)
def r_scale_learnt(fs, prm):
    """The R scale of the learnt model alone: the inverse-gamma posterior's beta / alpha,
    bounded; the prior hacc_scale^2 before any fix taught anything."""
    if fs[FS_R_ALPHA] <= 0.0:
        return prm[C.P_R_SCALE0]
    return min(max(fs[FS_R_BETA] / fs[FS_R_ALPHA], prm[C.P_R_SCALE_MIN]), prm[C.P_R_SCALE_MAX])


@njit(cache=True)
def r_scale_probability(fs, prm):
    """Posterior probability that the R scale differs from its prior (the learnt model), from
    the log odds ``update_scale_evidence`` keeps; 1 without model averaging."""
    if prm[C.P_NOISE_AVERAGING] == 0.0:
        return 1.0
    odds = fs[FS_R_LOG_ODDS]
    if odds >= 0.0:
        return 1.0 / (1.0 + math.exp(-odds))
    e = math.exp(odds)
    return e / (1.0 + e)


@njit(cache=True)
def r_scale_of(fs, prm):
    """The badge's R scale in use (true fix error variance / hacc^2): the prior hacc_scale^2
    and the learnt scale averaged by their posterior probabilities (``noise_model_averaging``;
    the learnt scale alone without it); the prior before any fix taught anything, and always
    when adaptation is off."""
    if prm[C.P_ADAPT] == 0.0 or fs[FS_R_ALPHA] <= 0.0:
        return prm[C.P_R_SCALE0]
    p = r_scale_probability(fs, prm)
    return (1.0 - p) * prm[C.P_R_SCALE0] + p * r_scale_learnt(fs, prm)


@njit(cache=True)
def update_scale_evidence(fs, prm, weight, e):
    """One fix's evidence that the R scale is not its prior, before alpha and beta learn it.

    The learning counts each fix as ``weight`` of an observation of the per-axis error variance
    ``e`` (in hacc^2, both axes: a likelihood s^-1 exp(-e / s) per whole fix, raised to the
    weight) and keeps the inverse-gamma posterior IG(alpha, beta) of s. Two models explain the
    fixes: M0, s = s0 (the prior hacc_scale^2), and M1, s learnt. The same tempered observation's
    predictive likelihood under each:
      M0: s0^-w exp(-w e / s0)
      M1: the IG posterior so far integrated,
          beta^alpha / Gamma(alpha) * Gamma(alpha + w) / (beta + w e)^(alpha + w),
    and the log posterior odds M1 : M0 (even at the start) gain log p1 - log p0: the Bayes
    factor, fix by fix. The odds forget at the learning's rate rho (dynamic model averaging,
    Raftery, Karny & Ettler, Technometrics 52(1), 2010: the model probabilities flattened by the
    power rho before each update), so a receiver that changes can still move them. M1's prior is
    the learning's (``noise_prior_fixes`` fixes at s0): its predictive is wide at first, and a
    sample of fixes consistent with s0 keeps the odds below even and the scale in use near s0
    (``r_scale_of``)."""
    if prm[C.P_NOISE_AVERAGING] == 0.0 or weight <= 0.0:
        return
    alpha = fs[FS_R_ALPHA]
    beta = fs[FS_R_BETA]
    if beta <= 0.0 or beta + weight * e <= 0.0:
        return  # outside the model the learning assumes
    s0 = prm[C.P_R_SCALE0]
    log_p1 = (alpha * math.log(beta) - math.lgamma(alpha) + math.lgamma(alpha + weight)
              - (alpha + weight) * math.log(beta + weight * e))
    log_p0 = -weight * math.log(s0) - weight * e / s0
    fs[FS_R_LOG_ODDS] = prm[C.P_FORGET] * fs[FS_R_LOG_ODDS] + log_p1 - log_p0


@njit(cache=True)
def learn_hacc_scale(fs, prm, r_hacc_m2, x, P, z_n, z_e, prior_var_m2, s_used, y_n, y_e):
    """Learn the R scale s (true fix error variance / hacc^2) from one applied fix: its hacc^2
    ``r_hacc_m2``, the scale ``s_used`` it was applied with, the mean per-axis position variance
    a = ``prior_var_m2`` of the prediction and the innovation y = (``y_n``, ``y_e``) before it,
    x and P after it.

    s ~ inverse-gamma IG(alpha, beta) with forgetting alpha, beta <- rho alpha, rho beta, s =
    beta / alpha, starting from the prior (``noise_prior_fixes`` fixes at ``hacc_scale``).

    - ``noise_information_weighting`` (default): covariance matching on the innovation (Mehra,
      IEEE TAC 17(5), 1972), E[y^T y / 2] = a + s r per axis, each fix weighted by its share of
      the information about s: the Fisher information of a + s r about s is r^2 / (2 (a + s r)^2),
      a fraction w = (s r / (a + s r))^2 of that of a fix checked against a known position
      (s at ``s_used``). alpha += w, beta += w (y^T y / 2 - a) / r. A sparse fix after minutes
      of dead reckoning (a >> s r) counts for w ~ 0; a fix 1-5 s after another for nearly 1.
    - otherwise: the variational-Bayes adaptive Kalman filter of Sarkka & Nummenmaa (IEEE TAC
      54(3), 2009), one fixed-point iteration per fix: alpha += 1 (two axes, 1/2 each),
      beta += ((z - H x+)^T (z - H x+) + tr(H P+ H^T)) / (2 r). Its term for a fix is
      s_used + w (s_true - s_used) on average, counted as a whole fix: each fix the prediction
      cannot check holds s at the value in use, so on the few dense fixes of a shift it stays
      near its prior (docs/fusion.md, "Noise learnt per badge").

    Only fixes the gate accepted are learnt from; s is bounded when used (``r_scale_of``), so an
    outlier burst cannot drive it to absurd values; without fixes it does not move.
    """
    rho = prm[C.P_FORGET]
    if fs[FS_R_ALPHA] <= 0.0:
        fs[FS_R_ALPHA] = prm[C.P_PRIOR_N]
        fs[FS_R_BETA] = prm[C.P_PRIOR_N] * prm[C.P_R_SCALE0]
    if prm[C.P_NOISE_WEIGHTING] != 0.0:
        c = s_used * r_hacc_m2
        weight = (c / (prior_var_m2 + c)) ** 2
        excess_m2 = 0.5 * (y_n * y_n + y_e * y_e) - prior_var_m2
        update_scale_evidence(fs, prm, weight, excess_m2 / r_hacc_m2)
        fs[FS_R_ALPHA] = rho * fs[FS_R_ALPHA] + weight
        fs[FS_R_BETA] = rho * fs[FS_R_BETA] + weight * excess_m2 / r_hacc_m2
        return
    e_n = z_n - x[0]
    e_e = z_e - x[1]
    e = 0.5 * (e_n * e_n + e_e * e_e + P[0, 0] + P[1, 1]) / r_hacc_m2
    update_scale_evidence(fs, prm, 1.0, e)
    fs[FS_R_ALPHA] = rho * fs[FS_R_ALPHA] + 1.0
    fs[FS_R_BETA] = rho * fs[FS_R_BETA] + e


@njit(cache=True)
def _emit(k, t, x, P, out, record, xpred, ppred, Facc, hx, hp, state, brk):
    out[OUT_T, k] = t
    out[OUT_N, k] = x[0]
    out[OUT_E, k] = x[1]
    out[OUT_PSI, k] = x[2]
    out[OUT_ACC, k] = radius95(P[0, 0], P[0, 1], P[1, 1])
    if record:
        c = 0
        for i in range(5):
            hx[k, i] = xpred[i]
            hx[k, 5 + i] = x[i]
            for j in range(i, 5):
                hp[k, HP_PRED + c] = ppred[i, j]
                hp[k, HP_POST + c] = P[i, j]
                c += 1
        hp[k, HP_F + 0] = Facc[0, 2]
        hp[k, HP_F + 1] = Facc[0, 3]
        hp[k, HP_F + 2] = Facc[0, 4]
        hp[k, HP_F + 3] = Facc[1, 2]
        hp[k, HP_F + 4] = Facc[1, 3]
        hp[k, HP_F + 5] = Facc[1, 4]
        hp[k, HP_F + 6] = Facc[2, 3]
        for i in range(5):
            for j in range(5):
                Facc[i, j] = 1.0 if i == j else 0.0
        hx[k, HX_BREAK] = 1.0 if brk else 0.0
        hx[k, HX_STYLE_CHANGES] = state[IS_STYLE_CHANGES]


@njit(cache=True)
def _fix(fi, x, P, state, fs, prm, fix, fix_res, omega_rad_s, duration_s, fraction):
    """Apply fix fi, which falls at ``fraction`` (0..1) of a segment of ``duration_s`` with raw
    gyro rate ``omega_rad_s``. Returns (emit_point, chain_break).

    The course variance grows by two turn terms (both 0 on a straight segment):
    - lag: the receiver's course is the direction of motion over the last second, so in a turn
      it lags the badge heading by about ``course_lag_s`` times the turn rate:
      (course_lag_s * (omega - b_z))^2;
    - spread: protocol v1 spreads the segment's net turn D = (omega - b_z) * duration evenly,
      while the true turn may sit anywhere in it; for a sharp turn at a uniform position the
      heading at fraction u is off by D * (1[u > v] - u), of variance D^2 u (1 - u).
    """
    state[IS_FIXES_SEEN] += 1
    has_course = fix[fi, FIX_COURSE] != 0.0
    scale = r_scale_of(fs, prm)
    r_pos = fix[fi, FIX_RPOS] * scale
    fix_res[fi, FR_RPOS] = r_pos
    fix_res[fi, FR_WITHDREW] = -1.0
    if state[IS_INITIALISED] == 0:
        initialise(x, P, state, fix[fi, FIX_N], fix[fi, FIX_E], fix[fi, FIX_PSI], has_course,
                   r_pos, fix[fi, FIX_RPSI], prm)
        fix_res[fi, FR_STATUS] = FIX_INITIALISED
        fix_res[fi, FR_NIS] = 0.0
        return True, True
    prior_var_m2 = 0.5 * (P[0, 0] + P[1, 1])
    y_n = fix[fi, FIX_N] - x[0]
    y_e = fix[fi, FIX_E] - x[1]
    rate = omega_rad_s - x[3]
    lag = prm[C.P_COURSE_LAG_S] * rate
    turn = rate * duration_s
    spread = prm[C.P_TURN_COURSE_SCALE] * turn * turn * fraction * (1.0 - fraction)
    status, nis, brk = update_fix(x, P, state, fix[fi, FIX_N], fix[fi, FIX_E], fix[fi, FIX_PSI],
                                  has_course, r_pos, fix[fi, FIX_RPSI] + lag * lag + spread, prm)
    fix_res[fi, FR_STATUS] = status
    fix_res[fi, FR_NIS] = nis
    if prm[C.P_ADAPT] != 0.0 and (status == FIX_ACCEPTED or status == FIX_COURSE_REJECTED):
        learn_hacc_scale(fs, prm, fix[fi, FIX_RPOS], x, P, fix[fi, FIX_N], fix[fi, FIX_E],
                         prior_var_m2, scale, y_n, y_e)
    return status != FIX_REJECTED, brk


@njit(cache=True)
def _snapshot(x, P, xpred, ppred):
    for i in range(5):
        xpred[i] = x[i]
        for j in range(5):
            ppred[i, j] = P[i, j]


@njit(cache=True)
def _copy_filter(x, P, state, fs, to_x, to_P, to_state, to_fs):
    """Copy one filter's x, P, integer state and float state (its first N_FS_FILTER entries)."""
    for i in range(5):
        to_x[i] = x[i]
        for j in range(5):
            to_P[i, j] = P[i, j]
    for i in range(N_IS):
        to_state[i] = state[i]
    for i in range(N_FS_FILTER):
        to_fs[i] = fs[i]


@njit(cache=True)
def _load_copy(fs, sx, sP, s_is, s_fs):
    """The carried copy (stored in the badge's float state) into working arrays."""
    for i in range(5):
        sx[i] = fs[FS_SH_X + i]
        for j in range(5):
            sP[i, j] = fs[FS_SH_P + 5 * i + j]
    for i in range(N_FS_FILTER):
        s_fs[i] = fs[FS_SH_FS + i]
    for i in range(N_IS):
        s_is[i] = int(fs[FS_SH_IS + i])


@njit(cache=True)
def _store_copy(fs, sx, sP, s_is, s_fs):
    """Working arrays into the carried copy (the inverse of ``_load_copy``)."""
    for i in range(5):
        fs[FS_SH_X + i] = sx[i]
        for j in range(5):
            fs[FS_SH_P + 5 * i + j] = sP[i, j]
    for i in range(N_FS_FILTER):
        fs[FS_SH_FS + i] = s_fs[i]
    for i in range(N_IS):
        fs[FS_SH_IS + i] = float(s_is[i])


@njit(cache=True)
def _uplink(x, P, state, fs, prm, u, fi, up_f, up_i, seg, fix, out, up_res, fix_res, record, hx, hp,
            Facc, xpred, ppred, k, cut):
    """One uplink u of one badge (its fix fi, or -1: processed without it), points from row k.
    Returns (next row, cut)."""
    own_time = prm[C.P_OWN_TIME] != 0.0
    tolerance = prm[C.P_TOLERANCE]
    zaru = prm[C.P_ZARU_ON] != 0.0
    zaru_min_s = prm[C.P_ZARU_MIN_S]
    t0 = up_f[u, UP_T0]
    end = up_f[u, UP_END]
    k_start = k
    up_res[u, UR_GAP] = 0.0
    if state[IS_HAS_TIME] != 0:
        dt = t0 - fs[FS_TIME]
        if dt > tolerance:
            up_res[u, UR_GAP] = dt
            state[IS_GAPS] += 1
            fs[FS_GAP_SECONDS] += dt
            if state[IS_INITIALISED] != 0:
                # a lost heading is reset, not propagated: the smoother must cut there
                cut = inflate_gap(x, P, state, dt, prm)
            _take_stand(fs)  # what the gyro saw in the gap is unknown: no stand
            t_last = t0
        else:
            if dt < -tolerance:
                state[IS_OVERLAPS] += 1
            t_last = fs[FS_TIME]
    else:
        t_last = t0
    state[IS_HAS_TIME] = 1
    fix_pending = fi >= 0
    t_fix = 0.0
    if fix_pending:
        t_fix = min(max(fix[fi, FIX_T], t0), end)
    seg_t = t0
    for s in range(up_i[u, UI_SEG], up_i[u + 1, UI_SEG]):
        n = int(seg[s, SEG_STEPS])
        dur = seg[s, SEG_DUR]
        amp4 = seg[s, SEG_AMP4]
        seg_end = seg_t + dur
        omega = seg[s, SEG_DPSI] / dur if dur > 0.0 else 0.0
        here = fix_pending and t_fix <= seg_end + 1e-9
        initialised = state[IS_INITIALISED] != 0
        if n == 0:
            rest = dur
            if here:
                part = min(max(t_fix - seg_t, 0.0), dur) if own_time else 0.0
                if initialised:
                    predict_time(x, P, part, omega, prm, record, Facc)
                rest = dur - part
                _snapshot(x, P, xpred, ppred)
                emit, brk = _fix(fi, x, P, state, fs, prm, fix, fix_res, omega, dur,
                                 part / dur if dur > 0.0 else 0.0)
                fix_pending = False
                if emit:
                    t_last = max(t_fix if own_time else seg_t, t_last)
                    _emit(k, t_last, x, P, out, record, xpred, ppred, Facc, hx, hp, state, brk or cut)
                    k += 1
                    cut = False
                initialised = state[IS_INITIALISED] != 0
            if initialised:
                predict_time(x, P, rest, omega, prm, record, Facc)
                t_last = max(seg_end, t_last)
                if not zaru or zero_rate_passes(x, P, seg[s, SEG_DPSI], dur, prm):
                    fs[FS_STAND_DPSI] += seg[s, SEG_DPSI]  # the stand goes on
                    fs[FS_STAND_S] += dur
                    _emit(k, t_last, x, P, out, record, x, P, Facc, hx, hp, state, cut)
                else:
                    # A turn in place: it ends the stand before it (whose update goes
                    # with this point) and is no part of one.
                    state[IS_ZARU_REJECTED] += 1
                    stand_dpsi, stand_s = _take_stand(fs)
                    _snapshot(x, P, xpred, ppred)
                    if stand_s >= zaru_min_s:
                        update_zero_rate(x, P, state, stand_dpsi, stand_s, prm)
                    _emit(k, t_last, x, P, out, record, xpred, ppred, Facc, hx, hp, state, cut)
                k += 1
                cut = False
        else:
            dt_step = dur / n
            # Where the segment's turn goes (``segment_turn_place``): 0 spread evenly
            # over its steps; 1 after its last step (closed by the heading rule);
            # 2 before its first step (it follows, in this uplink, a segment the heading
            # rule closed, so it starts with the rest of that turn). The steps then
            # integrate the gyro at the estimated bias (no mean turn, same Jacobian) and
            # the net turn dpsi - b D is applied at its place.
            place = 0
            if prm[C.P_TURN_PLACE] != 0.0 and dur > 0.0:
                if abs(seg[s, SEG_DPSI]) >= prm[C.P_CLOSE_TURN_RAD]:
                    place = 1
                elif (s > up_i[u, UI_SEG]
                      and abs(seg[s - 1, SEG_DPSI]) >= prm[C.P_CLOSE_TURN_RAD]):
                    place = 2
            jump = 0.0
            if place != 0:
                jump = seg[s, SEG_DPSI] - x[3] * dur
                omega = x[3]
            if place == 2 and initialised:
                x[2] = wrap_2pi(x[2] + jump)
            recall = track_step_style(x, P, state, fs, amp4, n, initialised, prm)
            # The wearer walks: the stand before is over (shorter ones are pauses
            # between steps, no information), its update goes with the first step.
            stand_dpsi, stand_s = _take_stand(fs)
            stand = zaru and initialised and stand_s >= zaru_min_s
            q_turn = 0.0
            if initialised and prm[C.P_TURN_SCALE] > 0.0:
                q_turn = turn_variance_per_step(x, n, amp4, seg[s, SEG_DPSI], dur, prm)
            m = n + 1  # the fix goes before step m (n + 1: not in this segment)
            if here:
                m = int(math.floor((t_fix - seg_t) / dt_step + 1e-9))
                m = min(max(m, 0), n)
            for step in range(n + 1):
                step_dt = dt_step
                if step == m:
                    step_start = seg_t + m * dt_step
                    part = 0.0
                    if own_time:
                        part = min(max(t_fix - step_start, 0.0), dt_step)
                    if initialised:
                        predict_time(x, P, part, omega, prm, record, Facc)
                    step_dt = dt_step - part
                    _snapshot(x, P, xpred, ppred)
                    emit, brk = _fix(fi, x, P, state, fs, prm, fix, fix_res, omega, dur,
                                     (m * dt_step + part) / dur)
                    fix_pending = False
                    if emit:
                        t_last = max(step_start + part, t_last)
                        _emit(k, t_last, x, P, out, record, xpred, ppred, Facc, hx, hp, state,
                              brk or cut)
                        k += 1
                        cut = False
                    initialised = state[IS_INITIALISED] != 0
                if step == n:
                    break
                if initialised:
                    predict_step(x, P, amp4, step_dt, omega,
                                 state[IS_HEADING_KNOWN] != 0, prm, record, Facc, q_turn)
                    if place == 1 and step == n - 1:
                        x[2] = wrap_2pi(x[2] + jump)
                    state[IS_STEPS] += 1
                    t_last = max(seg_t + (step + 1) * dt_step, t_last)
                    if recall >= 0 or stand:
                        # the remembered dK and the stand's bias measurement, as this
                        # point's update (the smoother sees it)
                        _snapshot(x, P, xpred, ppred)
                        if recall >= 0:
                            recall_style(x, P, fs, recall)
                        if stand:
                            update_zero_rate(x, P, state, stand_dpsi, stand_s, prm)
                        recall = -1
                        stand = False
                        _emit(k, t_last, x, P, out, record, xpred, ppred, Facc, hx, hp, state,
                              cut)
                    else:
                        _emit(k, t_last, x, P, out, record, x, P, Facc, hx, hp, state, cut)
                    k += 1
                    cut = False
        seg_t = seg_end
    if fix_pending:
        # No segment reaches the fix time (e.g. a fix-only uplink): apply it at the end.
        _snapshot(x, P, xpred, ppred)
        emit, brk = _fix(fi, x, P, state, fs, prm, fix, fix_res, x[3], 0.0, 0.0)  # no turn
        if emit:
            t_last = max(end, t_last)
            _emit(k, t_last, x, P, out, record, xpred, ppred, Facc, hx, hp, state, brk or cut)
            k += 1
            cut = False
    up_res[u, UR_NPTS] = k - k_start
    fs[FS_TIME] = max(end, t_last)
    return k, cut


@njit(cache=True)
def run(X, PP, FS, IS, prm, badge_up, up_f, up_i, seg, fix, out, up_res, fix_res, record, hx, hp):
    """Process uplinks badge_up[b]..badge_up[b+1] of every badge b, in badge-time order.

    Inputs: up_f[u] = (t0, end); up_i[u] = (first segment, fix index or -1, first output row),
    with one extra row u = n_uplinks closing the segment/output ranges; seg[s] = (steps,
    duration s, A^(1/4), dheading rad); fix[f] = (time, N, E, course rad, has course, R_pos,
    R_psi). Outputs: out[:, k] = (t, N, E, psi, 95 % radius), each badge's points contiguous
    from the first row reserved for its first uplink; up_res[u] = (points written for uplink u,
    gap before it in s, 0 = none); fix_res[f] = (status, NIS, R_pos, FR_WITHDREW).
    With ``record``, hx/hp receive per point x_pred, x_post, break flag / P_pred, P_post, F
    (layouts HX_*, HP_*).

    Withdrawing an accepted fix (``withdraw_min_gap_s`` > 0; docs/fusion.md): after each
    accepted sparse fix z1 a copy of the filter without it (its uplink processed again with the
    fix removed) is carried in FS (FS_SH_*) through the next uplinks, by the same ``_uplink``.
    Costs, each fix at min(NIS, gate threshold T): z1 good = NIS1 + T per fix the gate rejects
    since; z1 an outlier = T + each such fix's cost in the copy. At the
    ``withdraw_after_rejections``-th rejection, if the copy's gate accepts the fix and its cost
    is lower, the filter continues from the copy (the uplink processed again from the copy's
    state before it, the chain cut). An accepted fix or a re-initialisation drops the copy.
    """
    Facc = np.eye(5)
    xpred = np.empty(5)
    ppred = np.empty((5, 5))
    withdraw = prm[C.P_WITHDRAW_GAP_S] > 0.0
    # The copy's pass writes into scratch outputs; pre_* / sh0_*: a filter before the uplink.
    out_sh = np.empty_like(out)
    up_res_sh = np.empty_like(up_res)
    fix_res_sh = np.empty_like(fix_res)
    Facc_sh = np.eye(5)
    sx = np.empty(5)
    sP = np.empty((5, 5))
    s_is = np.empty(N_IS, dtype=np.int64)
    s_fs = np.empty(N_FS_FILTER)
    pre_x = np.empty(5)
    pre_P = np.empty((5, 5))
    pre_is = np.empty(N_IS, dtype=np.int64)
    pre_fs = np.empty(N_FS_FILTER)
    sh0_x = np.empty(5)
    sh0_P = np.empty((5, 5))
    sh0_is = np.empty(N_IS, dtype=np.int64)
    sh0_fs = np.empty(N_FS_FILTER)
    for b in range(badge_up.shape[0] - 1):
        x = X[b]
        P = PP[b]
        state = IS[b]
        fs = FS[b]
        for i in range(5):
            for j in range(5):
                Facc[i, j] = 1.0 if i == j else 0.0
        # Points of a badge are written contiguously from its first reserved row.
        k = up_i[badge_up[b], UI_OUT]
        cut = False  # the next point does not follow from the previous one by the model
        candidate = -1  # index in this run of the fix the copy is without (-1: none or earlier)
        for u in range(badge_up[b], badge_up[b + 1]):
            fi = up_i[u, UI_FIX]
            k_start = k
            carried = withdraw and fs[FS_SH_ACTIVE] != 0.0
            if fi >= 0 and withdraw:
                _copy_filter(x, P, state, fs, pre_x, pre_P, pre_is, pre_fs)
            if carried:
                _load_copy(fs, sx, sP, s_is, s_fs)
                if fi >= 0:
                    _copy_filter(sx, sP, s_is, s_fs, sh0_x, sh0_P, sh0_is, sh0_fs)
                _uplink(sx, sP, s_is, s_fs, prm, u, fi, up_f, up_i, seg, fix, out_sh, up_res_sh,
                        fix_res_sh, False, hx, hp, Facc_sh, xpred, ppred, k_start, False)
            k, cut = _uplink(x, P, state, fs, prm, u, fi, up_f, up_i, seg, fix, out, up_res, fix_res,
                             record, hx, hp, Facc, xpred, ppred, k, cut)
            if fi < 0 or not withdraw:
                if carried:
                    _store_copy(fs, sx, sP, s_is, s_fs)
                continue
            status = fix_res[fi, FR_STATUS]
            t_fix = min(max(fix[fi, FIX_T], up_f[u, UP_T0]), up_f[u, UP_END])
            sparse = t_fix - fs[FS_LAST_FIX_T] > prm[C.P_WITHDRAW_GAP_S]
            fs[FS_LAST_FIX_T] = t_fix
            fs[FS_SH_ACTIVE] = 0.0
            base_x, base_P, base_is, base_fs = pre_x, pre_P, pre_is, pre_fs
            if carried and status == FIX_REJECTED:
                threshold = prm[C.P_GATE3] if fix[fi, FIX_COURSE] != 0.0 else prm[C.P_GATE2]
                keep = fs[FS_SH_COST_KEEP] + threshold  # rejected: explained as an outlier
                s_status = fix_res_sh[fi, FR_STATUS]
                s_used = s_status == FIX_ACCEPTED or s_status == FIX_COURSE_REJECTED
                drop = fs[FS_SH_COST_DROP] + (min(fix_res_sh[fi, FR_NIS], threshold) if s_used
                                              else threshold)
                rejected = fs[FS_SH_REJECTED] + 1.0
                if s_used and drop < keep and rejected >= prm[C.P_WITHDRAW_N]:
                    # The copy explains the fixes better: continue from it, this uplink again.
                    # The withdrawn fix, now an outlier, is counted in the copy's state: it is
                    # also the base of the next copy, which may be withdrawn to in turn.
                    sh0_is[IS_FIXES_SEEN] += 1
                    sh0_is[IS_WITHDRAWN] += 1
                    _copy_filter(sh0_x, sh0_P, sh0_is, sh0_fs, x, P, state, fs)
                    k, cut = _uplink(x, P, state, fs, prm, u, fi, up_f, up_i, seg, fix, out,
                                     up_res, fix_res, record, hx, hp, Facc, xpred, ppred, k_start,
                                     True)
                    fs[FS_LAST_FIX_T] = t_fix
                    fix_res[fi, FR_WITHDREW] = candidate if candidate >= 0 else WITHDREW_EARLIER
                    status = fix_res[fi, FR_STATUS]
                    base_x, base_P, base_is, base_fs = sh0_x, sh0_P, sh0_is, sh0_fs
                    candidate = -1
                else:
                    _store_copy(fs, sx, sP, s_is, s_fs)
                    fs[FS_SH_ACTIVE] = 1.0
                    fs[FS_SH_COST_KEEP] = keep
                    fs[FS_SH_COST_DROP] = drop
                    fs[FS_SH_REJECTED] = rejected
                    continue
            if sparse and (status == FIX_ACCEPTED or status == FIX_COURSE_REJECTED):
                # A new candidate: carry the filter without this fix along.
                _copy_filter(base_x, base_P, base_is, base_fs, sx, sP, s_is, s_fs)
                _uplink(sx, sP, s_is, s_fs, prm, u, -1, up_f, up_i, seg, fix, out_sh, up_res_sh,
                        fix_res_sh, False, hx, hp, Facc_sh, xpred, ppred, k_start, False)
                _store_copy(fs, sx, sP, s_is, s_fs)
                fs[FS_SH_ACTIVE] = 1.0
                fs[FS_SH_COST_KEEP] = fix_res[fi, FR_NIS]
                fs[FS_SH_COST_DROP] = prm[C.P_GATE3] if fix[fi, FIX_COURSE] != 0.0 else prm[C.P_GATE2]
                fs[FS_SH_REJECTED] = 0.0
                candidate = fi


# Flat layout of one uplink for run_one (built by fusion._pack.flat_one).
FLAT_T0 = 0
FLAT_END = 1
FLAT_N_SEG = 2
FLAT_HAS_FIX = 3
FLAT_FIX = 4  # N_FIX_COLS values
FLAT_SEG = FLAT_FIX + N_FIX_COLS  # then 4 values per segment


@njit(cache=True)
def run_one(X, PP, FS, IS, prm, flat, out, res):
    """``run`` for one uplink of one badge given as one flat array (the real-time path, where
    building five small arrays in Python would cost more than the filtering). res receives
    (points written, gap s, fix status, fix NIS, FR_WITHDREW)."""
    n_seg = int(flat[FLAT_N_SEG])
    up_f = np.empty((1, 2))
    up_f[0, UP_T0] = flat[FLAT_T0]
    up_f[0, UP_END] = flat[FLAT_END]
    up_i = np.empty((2, 3), dtype=np.int64)
    up_i[0, UI_SEG] = 0
    up_i[0, UI_FIX] = 0 if flat[FLAT_HAS_FIX] != 0.0 else -1
    up_i[0, UI_OUT] = 0
    up_i[1, UI_SEG] = n_seg
    up_i[1, UI_FIX] = -1
    up_i[1, UI_OUT] = out.shape[1]
    seg = np.ascontiguousarray(flat[FLAT_SEG:FLAT_SEG + 4 * n_seg]).reshape((n_seg, 4))
    fix = np.ascontiguousarray(flat[FLAT_FIX:FLAT_FIX + N_FIX_COLS]).reshape((1, N_FIX_COLS))
    up_res = np.empty((1, 2))
    fix_res = np.zeros((1, N_FR))
    # (Local, writable arrays: the same argument types as the Python-level calls of run, so the
    # one compiled specialisation serves both.)
    badge_up = np.empty(2, dtype=np.int64)
    badge_up[0] = 0
    badge_up[1] = 1
    run(X, PP, FS, IS, prm, badge_up, up_f, up_i, seg, fix, out, up_res, fix_res, False,
        np.zeros((1, N_HX)), np.zeros((1, N_HP)))
    res[0] = up_res[0, UR_NPTS]
    res[1] = up_res[0, UR_GAP]
    res[2] = fix_res[0, FR_STATUS]
    res[3] = fix_res[0, FR_NIS]
    res[4] = fix_res[0, FR_WITHDREW]
