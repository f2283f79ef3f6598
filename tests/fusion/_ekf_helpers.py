"""Test support for the EKF tests: a small walk generator and the FilterPy oracle.

The generator is deliberately simple (``fusion.simulator`` is the realistic one): random
segments of steps or standing, raw gyro increments with a turn-on bias, fixes from the truth with
hacc-sized noise, occasionally without course, occasionally multipath. The oracle runs the same
model step by step with ``filterpy.kalman.ExtendedKalmanFilter`` (dense F, Q, FilterPy's update)
around an independent, plain-Python rendering of the timing rules of docs/fusion.md.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from fusion._kernel import STYLE_SLOTS
from fusion.config import FilterConfig, chi2_quantile
from fusion.geodesy import LocalFrame
from fusion.uplink import SEGMENT_HEADING_LIMIT_DEG, Fix, Segment, Uplink

FRAME = LocalFrame(-27.6, -48.5, 10.0)
T_START = 1_760_000_000


@dataclass
class Walk:
    uplinks: list[Uplink]
    truth_t: np.ndarray
    truth_n: np.ndarray
    truth_e: np.ndarray

    def truth_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.interp(t, self.truth_t, self.truth_n), np.interp(t, self.truth_t, self.truth_e)


def make_walk(
    seed: int,
    n_uplinks: int = 40,
    *,
    bias_deg_s: float = 0.5,
    k_true: float = 0.46,
    fix_every: int = 2,
    multipath_prob: float = 0.0,
    no_course_prob: float = 0.1,
    gap_prob: float = 0.0,
    first_fix_course: bool = True,
    gap_range_s: tuple[int, int] = (20, 90),
    amplitude_range: tuple[float, float] = (2.0, 5.0),
) -> Walk:
    """A random walk. The default amplitude range changes the segment amplitude by up to 12 %
    in A^(1/4) at a constant K (many step-style detections: good for the oracle tests); a narrow
    range is one steady step style."""
    rng = np.random.default_rng(seed)
    t = float(T_START)
    north = rng.uniform(-50, 50)
    east = rng.uniform(-50, 50)
    heading = rng.uniform(0, 2 * math.pi)
    truth_t = [t]
    truth_n = [north]
    truth_e = [east]
    truth_walking = [False]
    truth_psi = [heading]
    uplinks: list[Uplink] = []
    for u in range(n_uplinks):
        if u > 0 and rng.random() < gap_prob:
            # lost uplink(s): the wearer keeps walking straight, nothing reported
            lost = float(rng.integers(*gap_range_s))
            for _ in range(int(lost / 0.5)):
                t += 0.5
                north += 0.7 * math.cos(heading)
                east += 0.7 * math.sin(heading)
                truth_t.append(t)
                truth_n.append(north)
                truth_e.append(east)
                truth_walking.append(True)
                truth_psi.append(heading)
        t0 = math.floor(t)
        # The badge's segment 0 counts from t0 (whole seconds): it also covers the fraction of a
        # second before the true start t, so segment 0's reported duration is longer by that.
        lead = round(t - t0, 1)
        segments = []
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 0.2:
                duration = round(float(rng.uniform(1.0, 8.0)), 1)
                raw = bias_deg_s * duration + rng.normal(0, 0.05)
                segments.append(Segment(0, round(duration + lead, 1), 0.0, round(raw, 2)))
                lead = 0.0
                t += duration
                truth_t.append(t)
                truth_n.append(north)
                truth_e.append(east)
                truth_walking.append(False)
                truth_psi.append(heading)
                continue
            steps = int(rng.integers(1, 25))
            duration = round(steps * float(rng.uniform(0.5, 0.65)), 1)
            amplitude = round(float(rng.uniform(*amplitude_range)), 2)
            turn_deg = float(rng.uniform(-14, 14))
            dt = duration / steps
            for _ in range(steps):
                length = k_true * amplitude**0.25 * (1 + rng.normal(0, 0.03))
                north += length * math.cos(heading)
                east += length * math.sin(heading)
                heading = (heading + math.radians(turn_deg / steps)) % (2 * math.pi)
                t += dt
                truth_t.append(t)
                truth_n.append(north)
                truth_e.append(east)
                truth_walking.append(True)
                truth_psi.append(heading)
            raw = turn_deg + bias_deg_s * duration + rng.normal(0, 0.05 * math.sqrt(steps))
            segments.append(Segment(steps, round(duration + lead, 1), amplitude, round(raw, 2)))
            lead = 0.0
        end = t0 + sum(s.duration_s for s in segments)
        assert abs(end - t) < 1e-4, (end, t, t0, segments)
        fix = None
        if u % fix_every == 0:
            offset = round(float(rng.uniform(0, end - t0)), 1)
            t_fix = t0 + offset
            idx = int(np.searchsorted(truth_t, t_fix, side="right")) - 1
            hacc = round(float(rng.uniform(2, 5)), 2)
            fn = truth_n[idx] + rng.normal(0, hacc)
            fe = truth_e[idx] + rng.normal(0, hacc)
            if rng.random() < multipath_prob:
                angle = rng.uniform(0, 2 * math.pi)
                dist = rng.uniform(20, 50)
                fn += dist * math.cos(angle)
                fe += dist * math.sin(angle)
            with_course = truth_walking[idx] and rng.random() >= no_course_prob
            if u == 0:
                with_course = first_fix_course
            course = None
            cacc = None
            if with_course:
                course = round(math.degrees(truth_psi[idx] + rng.normal(0, math.radians(4))) % 360, 2)
                if course >= 360.0:
                    course = 0.0
                cacc = 4
            lat, lon = FRAME.to_geodetic(fn, fe)
            fix = Fix(offset, round(lat, 7), round(lon, 7), 10, hacc, course, cacc)
        uplinks.append(Uplink(t0=t0, segments=tuple(segments), fix=fix))
        t = end
    return Walk(uplinks, np.array(truth_t), np.array(truth_n), np.array(truth_e))


# ------------------------------------------------------------------------------------------
# FilterPy oracle


def _wrap_2pi(a: float) -> float:
    w = a % (2 * math.pi)
    return 0.0 if w >= 2 * math.pi else w


def _wrap_pi(a: float) -> float:
    w = a % (2 * math.pi)
    return w - 2 * math.pi if w > math.pi else w


class _EKF(ExtendedKalmanFilter):
    def __init__(self) -> None:
        super().__init__(dim_x=5, dim_z=3)
        self.next_x = np.zeros((5, 1))

    def predict_x(self, u=0) -> None:  # noqa: ANN001 - FilterPy's signature
        self.x = self.next_x


class Oracle:
    """FUSION.md model on FilterPy, one step at a time. Records every output point."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.c = config or FilterConfig()
        self.kf = _EKF()
        self.initialised = False
        self.heading_known = False
        self.time: float | None = None
        self.consecutive = 0
        self.origin_alone = False  # the position rests on its (re-)initialising fix alone
        self.counts = {"outliers": 0, "reinits": 0, "gaps": 0, "fixes_used": 0, "steps": 0,
                       "zaru_used": 0, "zaru_rejected": 0, "style_changes": 0,
                       "courses_rejected": 0, "withdrawn": 0, "fixes_seen": 0}
        self.course_consecutive = 0
        self.amp_ref = 0.0  # reference A^(1/4) of the step-style detector
        self.stand = (0.0, 0.0)  # the stand in progress: raw gyro integral rad, duration s
        # step constant remembered per style: [A^(1/4), dK, variance]
        self.styles: list[list[float]] = []
        self.points: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.nis: list[float] = []
        d = math.pi / 180
        c = self.c
        self.q_pos_step = c.step_position_sigma_m**2
        self.q_pos_s = c.position_sigma_m_per_sqrt_s**2
        self.q_psi_step = (c.step_heading_sigma_deg * d) ** 2
        self.q_psi_s = (c.heading_sigma_deg_per_sqrt_s * d) ** 2
        self.q_b = (c.gyro_bias_sigma_deg_s_per_sqrt_s * d) ** 2
        self.q_dk = c.step_constant_sigma_per_step**2
        # Noise learnt per badge (docs/fusion.md): the R scale ~ IG(alpha, beta).
        self.alpha = self.beta = 0.0
        # ... and the log posterior odds of that learnt scale against the prior one.
        self.log_odds = 0.0
        self.last_status = ""
        self.last_nis = 0.0
        # Withdrawing an accepted fix (docs/fusion.md): the filter without the last accepted
        # sparse fix, carried along, and the two explanations' costs since it.
        self.last_fix_t = 0.0
        self.copy: Oracle | None = None
        self.cost_keep = self.cost_drop = 0.0
        self.rejected_since = 0  # fixes the gate rejected since the one the copy is without

    def r_scale_learnt(self) -> float:
        c = self.c
        if self.alpha <= 0.0:
            return c.hacc_scale**2
        return min(max(self.beta / self.alpha, c.hacc_scale_min**2), c.hacc_scale_max**2)

    def r_scale_probability(self) -> float:
        """Posterior probability of the learnt scale against the prior one."""
        if not self.c.noise_model_averaging:
            return 1.0
        return 1.0 / (1.0 + math.exp(-self.log_odds))

    def r_scale(self) -> float:
        """R scale in use: the prior until a fix taught something, then the prior and the
        learnt scale averaged by their posterior probabilities; bounded."""
        c = self.c
        if not c.adapt_noise or self.alpha <= 0.0:
            return c.hacc_scale**2
        p = self.r_scale_probability()
        return (1.0 - p) * c.hacc_scale**2 + p * self.r_scale_learnt()

    def evidence(self, w: float, e: float) -> None:
        """The fix's Bayes factor, learnt scale against the prior one (docs/fusion.md): the
        inverse-gamma predictive of the tempered observation e (weight w) against s0's."""
        c = self.c
        if not c.noise_model_averaging or w <= 0.0:
            return
        a, b, s0 = self.alpha, self.beta, c.hacc_scale**2
        if b <= 0.0 or b + w * e <= 0.0:
            return
        log_p1 = (a * math.log(b) - math.lgamma(a) + math.lgamma(a + w)
                  - (a + w) * math.log(b + w * e))
        log_p0 = -w * math.log(s0) - w * e / s0
        self.log_odds = c.noise_forgetting * self.log_odds + log_p1 - log_p0

    def learn(self, r_hacc: float, z: np.ndarray, prior_var: float, s_used: float,
              innovation: np.ndarray) -> None:
        """R scale from one applied fix, with forgetting, as docs/fusion.md writes it: the
        information-weighted innovation matching, or (without ``noise_information_weighting``)
        the variational-Bayes update of Sarkka & Nummenmaa 2009, one iteration."""
        c = self.c
        if self.alpha <= 0.0:
            self.alpha = c.noise_prior_fixes
            self.beta = c.noise_prior_fixes * c.hacc_scale**2
        rho = c.noise_forgetting
        if c.noise_information_weighting:
            w = (s_used * r_hacc / (prior_var + s_used * r_hacc)) ** 2
            self.evidence(w, (0.5 * innovation @ innovation - prior_var) / r_hacc)
            self.alpha = rho * self.alpha + w
            self.beta = rho * self.beta + w * (0.5 * innovation @ innovation - prior_var) / r_hacc
            return
        e = z - self.kf.x[:2, 0]
        self.evidence(1.0, 0.5 * (e @ e + self.kf.P[0, 0] + self.kf.P[1, 1]) / r_hacc)
        self.alpha = rho * self.alpha + 1.0
        self.beta = rho * self.beta + 0.5 * (e @ e + self.kf.P[0, 0] + self.kf.P[1, 1]) / r_hacc

    # propagation -------------------------------------------------------------------------
    def _predict(self, x_next: np.ndarray, F: np.ndarray, q: list[float]) -> None:
        self.kf.F = F
        self.kf.Q = np.diag(q)
        self.kf.next_x = x_next.reshape(5, 1)
        self.kf.predict()

    def step(self, amp4: float, dt: float, omega: float, q_turn: float = 0.0) -> None:
        x = self.kf.x[:, 0]
        psi = x[2]
        d = (self.c.k_nominal - x[4]) * amp4
        F = np.eye(5)
        q_pos = self.q_pos_step + self.q_pos_s * dt + q_turn
        x_next = x.copy()
        if self.heading_known:
            x_next[0] += d * math.cos(psi)
            x_next[1] += d * math.sin(psi)
            F[0, 2] = -d * math.sin(psi)
            F[1, 2] = d * math.cos(psi)
            F[0, 4] = -amp4 * math.cos(psi)
            F[1, 4] = -amp4 * math.sin(psi)
        else:
            q_pos += 0.5 * d * d
        F[2, 3] = -dt
        x_next[2] = _wrap_2pi(psi + (omega - x[3]) * dt)
        self._predict(x_next, F, [q_pos, q_pos, self.q_psi_step + self.q_psi_s * dt, self.q_b * dt, self.q_dk])
        self.counts["steps"] += 1

    def time_only(self, dt: float, omega: float) -> None:
        if dt <= 0:
            return
        x = self.kf.x[:, 0]
        F = np.eye(5)
        F[2, 3] = -dt
        x_next = x.copy()
        x_next[2] = _wrap_2pi(x[2] + (omega - x[3]) * dt)
        self._predict(x_next, F, [self.q_pos_s * dt, self.q_pos_s * dt, self.q_psi_s * dt, self.q_b * dt, 0.0])

    # model additions (docs/fusion.md, "Model additions") ---------------------------------
    def zero_rate(self, dpsi_raw: float, duration: float) -> None:
        """ZARU: z = raw gyro integral of a whole stand = b_z * D + body rotation (+ the bias
        random walk's integral relative to its end, q_b D^3 / 3)."""
        c = self.c
        H = np.zeros((1, 5))
        H[0, 3] = duration
        R = np.array([[math.radians(c.zaru_rotation_sigma_deg) ** 2 + self.q_psi_s * duration
                       + self.q_b * duration**3 / 3.0]])
        z = np.array([[dpsi_raw]])
        if not self.zero_rate_passes(dpsi_raw, duration):
            self.counts["zaru_rejected"] += 1
            return
        self.counts["zaru_used"] += 1
        self.kf.update(z, lambda x: H, lambda x: H @ x, R=R)
        self.kf.x[2, 0] = _wrap_2pi(self.kf.x[2, 0])

    def zero_rate_passes(self, dpsi_raw: float, duration: float) -> bool:
        """The ZARU gate (1 dof) on a raw gyro integral over ``duration``."""
        c = self.c
        R = (math.radians(c.zaru_rotation_sigma_deg) ** 2 + self.q_psi_s * duration
             + self.q_b * duration**3 / 3.0)
        y = dpsi_raw - duration * self.kf.x[3, 0]
        S = duration**2 * self.kf.P[3, 3] + R
        return bool(y**2 / S <= chi2_quantile(c.zaru_gate_probability, 1))

    def style(self, amp4: float, n: int) -> int:
        """Step-style change: dK process noise when the segment's A^(1/4) departs from the
        reference of the recent walking; with the style memory, the old style's dK is stored and
        the slot remembered for the new amplitude returned (-1: none)."""
        c = self.c
        if amp4 <= 0.0:
            return -1
        if self.amp_ref <= 0.0:
            self.amp_ref = amp4
            return -1
        relative = abs(amp4 / self.amp_ref - 1.0)
        slot = -1
        if n >= c.style_change_min_steps and relative > c.style_change_threshold and c.style_change_k_gain > 0:
            if self.initialised:
                if c.style_memory:
                    self._remember(self.amp_ref)
                    slot = self._slot(amp4)
                sigma = min(c.style_change_k_gain * c.k_nominal * relative, c.style_change_max_k_sigma)
                self.kf.P[4, 4] += sigma**2
                self.counts["style_changes"] += 1
            self.amp_ref = amp4
            return slot
        self.amp_ref += (amp4 - self.amp_ref) * min(1.0, n / c.style_reference_steps)
        return -1

    def _slot(self, amp4: float) -> int:
        """Nearest remembered style within the style-change threshold (the last of equals)."""
        best, best_rel = -1, self.c.style_change_threshold
        for i, (stored, *_rest) in enumerate(self.styles):
            rel = abs(amp4 / stored - 1.0)
            if rel <= best_rel:
                best, best_rel = i, rel
        return best

    def _remember(self, amp4: float) -> None:
        # float32, the precision the kernel stores a remembered style at
        entry = [float(np.float32(v)) for v in (amp4, self.kf.x[4, 0], self.kf.P[4, 4])]
        slot = self._slot(amp4)
        if slot < 0 and len(self.styles) < STYLE_SLOTS:
            self.styles.append(entry)
            return
        if slot < 0:
            slot = max(range(len(self.styles)), key=lambda i: (self.styles[i][2], -i))
        self.styles[slot] = entry

    def recall(self, slot: int) -> None:
        """The remembered dK as a measurement of dK (H = e_4), R = its variance when stored."""
        H = np.zeros((1, 5))
        H[0, 4] = 1.0
        R = np.array([[self.styles[slot][2]]])
        self.kf.update(np.array([[self.styles[slot][1]]]), lambda x: H, lambda x: H @ x, R=R)
        self.kf.x[2, 0] = _wrap_2pi(self.kf.x[2, 0])

    def turn_variance(self, n: int, amp4: float, dpsi_raw: float, duration: float) -> float:
        """Per-step share of (net turn * segment length)^2 / 12 (the same for a placed turn)."""
        x = self.kf.x[:, 0]
        net = dpsi_raw - x[3] * duration
        d = (self.c.k_nominal - x[4]) * amp4
        return self.c.turn_position_noise_scale * (net * n * d) ** 2 / 12.0 / n

    # fixes -------------------------------------------------------------------------------
    def fix(self, zn: float, ze: float, course_deg: float | None, hacc: float, cacc: int | None,
            omega: float | None = None, duration: float = 0.0, fraction: float = 0.0) -> bool:
        c = self.c
        self.counts["fixes_seen"] += 1
        r_hacc = max(hacc, c.min_position_sigma_m) ** 2
        r_pos = r_hacc * self.r_scale()
        has_course = course_deg is not None
        psi_z = math.radians(course_deg) if has_course else 0.0
        sig_c = c.course_sigma_when_unknown_deg if cacc is None else float(cacc)
        r_psi = math.radians(max(sig_c, c.min_course_sigma_deg)) ** 2
        if self.initialised:
            # course lag in a turn: (lag * (omega - b_z))^2; no segment: no turn
            rate = 0.0 if omega is None else omega - self.kf.x[3, 0]
            spread = c.turn_course_noise_scale * (rate * duration) ** 2 * fraction * (1.0 - fraction)
            r_psi = r_psi + (c.course_lag_s * rate) ** 2 + spread
        if not self.initialised:
            self.kf.x = np.array([[zn], [ze], [_wrap_2pi(psi_z) if has_course else 0.0], [0.0], [0.0]])
            self.kf.P = np.diag([r_pos, r_pos, r_psi if has_course else math.radians(c.unknown_heading_sigma_deg) ** 2,
                                 math.radians(c.initial_gyro_bias_sigma_deg_s) ** 2, c.initial_step_constant_sigma**2])
            self.initialised = True
            self.heading_known = has_course
            self.origin_alone = True
            self.counts["fixes_used"] += 1
            self.last_status = "initialised"
            return True
        if has_course and not self.heading_known:
            self.kf.x[2, 0] = _wrap_2pi(psi_z)
            self.kf.P[2, :] = 0.0
            self.kf.P[:, 2] = 0.0
            self.kf.P[2, 2] = r_psi
            self.heading_known = True
            has_course = False
        m = 3 if has_course else 2
        H = np.zeros((m, 5))
        H[np.arange(m), np.arange(m)] = 1.0
        R = np.diag([r_pos, r_pos, r_psi][:m])
        z = np.array([[zn], [ze], [psi_z]][:m])

        def residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            y = a - b
            if m == 3:
                y[2, 0] = _wrap_pi(y[2, 0])
            return y

        y = residual(z, H @ self.kf.x)
        S = H @ self.kf.P @ H.T + R
        nis = float((y.T @ np.linalg.inv(S) @ y)[0, 0])
        self.nis.append(nis)
        self.last_nis = nis
        threshold = c.gate_threshold_3dof if m == 3 else c.gate_threshold_2dof
        course_dropped = False
        if m == 3 and not nis <= threshold:
            # Position alone passes its 2-dof gate: apply the fix without its course.
            nis2 = float((y[:2].T @ np.linalg.inv(S[:2, :2]) @ y[:2])[0, 0])
            drop_gate = (chi2_quantile(c.course_drop_position_gate_probability, 2)
                         if c.course_drop_position_gate_probability > 0 else -1.0)
            if nis2 <= drop_gate:
                course_dropped = True
                self.counts["courses_rejected"] += 1
                self.course_consecutive += 1
                if self.course_consecutive >= c.reinit_after_rejections:
                    self.course_consecutive = 0
                    self.kf.x[2, 0] = _wrap_2pi(psi_z)
                    self.kf.P[2, :] = 0.0
                    self.kf.P[:, 2] = 0.0
                    self.kf.P[2, 2] = r_psi
                m = 2
                H = H[:2]
                R = R[:2, :2]
                z = z[:2]
        elif m == 3:
            self.course_consecutive = 0
        if not course_dropped and not nis <= threshold:
            self.consecutive += 1
            needed = (c.reinit_after_rejections_of_origin if self.origin_alone
                      else c.reinit_after_rejections)
            if self.consecutive >= needed:
                self.consecutive = 0
                self.origin_alone = True
                self.counts["reinits"] += 1
                self.counts["fixes_used"] += 1
                rows = [0, 1, 2] if has_course else [0, 1]
                values = [zn, ze, _wrap_2pi(psi_z)]
                variances = [r_pos, r_pos, r_psi]
                for i in rows:
                    self.kf.x[i, 0] = values[i]
                    self.kf.P[i, :] = 0.0
                    self.kf.P[:, i] = 0.0
                    self.kf.P[i, i] = variances[i]
                self.last_status = "reinitialised"
                return True
            self.counts["outliers"] += 1
            self.last_status = "rejected"
            return False
        self.last_status = "course_dropped" if course_dropped else "accepted"
        if not course_dropped:
            self.consecutive = 0
        self.origin_alone = False
        self.counts["fixes_used"] += 1
        prior_var = 0.5 * (self.kf.P[0, 0] + self.kf.P[1, 1])
        innovation = np.array([zn, ze]) - self.kf.x[:2, 0]
        self.kf.update(z, lambda x: H, lambda x: H @ x, R=R, residual=residual)
        self.kf.x[2, 0] = _wrap_2pi(self.kf.x[2, 0])
        if c.adapt_noise:
            self.learn(r_hacc, np.array([zn, ze]), prior_var, self.r_scale(), innovation)
        return True

    def _emit(self, t: float) -> None:
        self.points.append((t, self.kf.x[:, 0].copy(), self.kf.P.copy()))

    # uplinks -----------------------------------------------------------------------------
    def _clone(self) -> Oracle:
        """The filter alone: no points, no statistics, no copy of its own."""
        kept = self.points, self.nis, self.copy
        self.points, self.nis, self.copy = [], [], None
        try:
            return copy.deepcopy(self)
        finally:
            self.points, self.nis, self.copy = kept

    def _become(self, other: Oracle) -> None:
        """Continue as ``other`` (a clone), keeping this one's points and statistics."""
        kept = self.points, self.nis, self.last_fix_t
        self.__dict__.update(copy.deepcopy(other).__dict__)
        self.points, self.nis, self.last_fix_t = kept

    def process(self, uplink: Uplink, frame: LocalFrame) -> None:
        """One uplink; at a fix, the test of the last accepted sparse fix against a copy of the
        filter without it (docs/fusion.md, "Withdrawing an accepted fix")."""
        c = self.c
        fix = uplink.fix
        carried, self.copy = self.copy, None
        if c.withdraw_min_gap_s <= 0.0 or fix is None:
            if carried is not None:
                carried._process(uplink, frame)
                self.copy = carried
            self._process(uplink, frame)
            return
        before = self._clone()
        carried_before = carried._clone() if carried is not None else None
        if carried is not None:
            carried._process(uplink, frame)
        n_points, n_nis = len(self.points), len(self.nis)
        self._process(uplink, frame)
        t0 = float(uplink.t0)
        t_fix = min(max(t0 + fix.offset_s, t0), t0 + sum(seg.duration_s for seg in uplink.segments))
        sparse = t_fix - self.last_fix_t > c.withdraw_min_gap_s
        self.last_fix_t = t_fix
        base = before
        if carried is not None and carried_before is not None and self.last_status == "rejected":
            threshold = c.gate_threshold_3dof if fix.course_deg is not None else c.gate_threshold_2dof
            keep = self.cost_keep + threshold
            used = carried.last_status in ("accepted", "course_dropped")
            drop = self.cost_drop + (min(carried.last_nis, threshold) if used else threshold)
            rejected = self.rejected_since + 1
            if used and drop < keep and rejected >= c.withdraw_after_rejections:
                del self.points[n_points:]
                del self.nis[n_nis:]
                carried_before.counts["withdrawn"] += 1  # also in the next copy's base
                carried_before.counts["fixes_seen"] += 1
                self._become(carried_before)
                self._process(uplink, frame)
                base = carried_before
            else:
                self.copy = carried
                self.cost_keep, self.cost_drop, self.rejected_since = keep, drop, rejected
                return
        if sparse and self.last_status in ("accepted", "course_dropped"):
            shadow = base._clone()
            shadow._process(dataclasses.replace(uplink, fix=None), frame)
            self.copy = shadow
            self.cost_keep = self.last_nis
            self.cost_drop = c.gate_threshold_3dof if fix.course_deg is not None else c.gate_threshold_2dof
            self.rejected_since = 0

    def _process(self, uplink: Uplink, frame: LocalFrame) -> None:
        c = self.c
        t0 = float(uplink.t0)
        end = t0 + sum(s.duration_s for s in uplink.segments)
        if self.time is not None:
            dt = t0 - self.time
            if dt > c.continuity_tolerance_s:
                self.counts["gaps"] += 1
                if self.initialised:
                    bound = c.max_walking_speed_m_s * dt
                    d = math.pi / 180
                    self.kf.P = self.kf.P + np.diag(
                        [bound**2, bound**2, (self.q_psi_s + (c.gap_heading_sigma_deg_per_sqrt_s * d) ** 2) * dt,
                         self.q_b * dt, 0.0])
                    unknown = math.radians(c.unknown_heading_sigma_deg) ** 2
                    if self.heading_known and self.kf.P[2, 2] > 0.25 * unknown:
                        self.heading_known = False
                        self.kf.P[2, :] = 0.0
                        self.kf.P[:, 2] = 0.0
                        self.kf.P[2, 2] = unknown
                t_last = t0
                self.stand = (0.0, 0.0)
            else:
                t_last = self.time
        else:
            t_last = t0
        fix = uplink.fix
        pending = fix is not None
        t_fix = 0.0
        if fix is not None:
            t_fix = min(max(t0 + fix.offset_s, t0), end)
            zn, ze = frame.ned_of_fix(fix.lat, fix.lon, float(fix.alt_m))

        def do_fix(omega: float | None = None, duration: float = 0.0, fraction: float = 0.0) -> bool:
            assert fix is not None
            return self.fix(zn, ze, fix.course_deg, fix.hacc_m, fix.cacc_deg, omega, duration, fraction)

        own = c.apply_fix_at_own_time
        close_rad = math.radians(SEGMENT_HEADING_LIMIT_DEG - 0.005)
        seg_t = t0
        for index, seg in enumerate(uplink.segments):
            dur = seg.duration_s
            seg_end = seg_t + dur
            omega = math.radians(seg.dheading_deg) / dur
            here = pending and t_fix <= seg_end + 1e-9
            if seg.steps == 0:
                rest = dur
                if here:
                    part = min(max(t_fix - seg_t, 0.0), dur) if own else 0.0
                    if self.initialised:
                        self.time_only(part, omega)
                    rest = dur - part
                    pending = False
                    if do_fix(omega, dur, part / dur if dur > 0.0 else 0.0):
                        t_last = max(t_fix if own else seg_t, t_last)
                        self._emit(t_last)
                if self.initialised:
                    self.time_only(rest, omega)
                    t_last = max(seg_end, t_last)
                    dpsi = math.radians(seg.dheading_deg)
                    if not c.zero_rate_update or self.zero_rate_passes(dpsi, dur):  # standing on
                        self.stand = (self.stand[0] + dpsi, self.stand[1] + dur)
                    else:  # a turn in place ends the stand
                        self.counts["zaru_rejected"] += 1
                        stand_dpsi, stand_s = self.stand
                        self.stand = (0.0, 0.0)
                        if stand_s >= c.zaru_min_duration_s:
                            self.zero_rate(stand_dpsi, stand_s)
                    self._emit(t_last)
            else:
                n = seg.steps
                dt_step = dur / n
                amp4 = math.sqrt(math.sqrt(max(seg.amplitude_ms2, 0.0)))
                # The turn at its place (segment_turn_place): after the last step of a segment
                # the +-15 deg rule closed, before the first step of the segment after one in
                # this uplink; the steps integrate the gyro at the estimated bias.
                place = 0
                if c.segment_turn_place and dur > 0.0:
                    if abs(math.radians(seg.dheading_deg)) >= close_rad:
                        place = 1
                    elif index > 0 and abs(math.radians(uplink.segments[index - 1].dheading_deg)) >= close_rad:
                        place = 2
                jump = 0.0
                if place:
                    jump = math.radians(seg.dheading_deg) - self.kf.x[3, 0] * dur
                    omega = self.kf.x[3, 0]
                if place == 2 and self.initialised:
                    self.kf.x[2, 0] = _wrap_2pi(self.kf.x[2, 0] + jump)
                recall = self.style(amp4, n)
                stand_dpsi, stand_s = self.stand  # walking again: the stand is over
                self.stand = (0.0, 0.0)
                stand = c.zero_rate_update and self.initialised and stand_s >= c.zaru_min_duration_s
                q_turn = 0.0
                if self.initialised and c.turn_position_noise_scale > 0:
                    q_turn = self.turn_variance(n, amp4, math.radians(seg.dheading_deg), dur)
                m = n + 1
                if here:
                    m = min(max(int(math.floor((t_fix - seg_t) / dt_step + 1e-9)), 0), n)
                for k in range(n + 1):
                    step_dt = dt_step
                    if k == m:
                        start = seg_t + m * dt_step
                        part = min(max(t_fix - start, 0.0), dt_step) if own else 0.0
                        if self.initialised:
                            self.time_only(part, omega)
                        step_dt = dt_step - part
                        pending = False
                        if do_fix(omega, dur, (m * dt_step + part) / dur):
                            t_last = max(start + part, t_last)
                            self._emit(t_last)
                    if k == n:
                        break
                    if self.initialised:
                        self.step(amp4, step_dt, omega, q_turn)
                        if place == 1 and k == n - 1:
                            self.kf.x[2, 0] = _wrap_2pi(self.kf.x[2, 0] + jump)
                        t_last = max(seg_t + (k + 1) * dt_step, t_last)
                        if recall >= 0:
                            self.recall(recall)
                            recall = -1
                        if stand:
                            self.zero_rate(stand_dpsi, stand_s)
                            stand = False
                        self._emit(t_last)
            seg_t = seg_end
        if pending:
            if do_fix():
                t_last = max(end, t_last)
                self._emit(t_last)
        self.time = max(end, t_last)


# A straight out-and-back patrol (250 m legs, U-turns of 12 steps of 15 degrees), one uplink per
# 5 s for the first 120 s and then per 30 s, fixes every 5 s and then every 240 s (the shift
# schedule), gyro bias 0.3 deg/s; each fix 2.5 m of noise (seeded per fix) and 3 deg of course.
_PATROL_STEP_S = 0.5
_PATROL_AMP = 3.0
_PATROL_K = 0.5


def patrol(duration_s: float, fix_times_s: list[float], outlier: tuple[int, float, float],
           frame: LocalFrame = FRAME, t_start: int = T_START) -> tuple[list[Uplink], np.ndarray]:
    """Uplinks and the truth (t, N, E) of the patrol; fix number ``outlier[0]`` is moved by
    ``outlier[1]`` m towards bearing ``outlier[2]`` deg (multipath). Times from ``t_start``."""
    length = _PATROL_K * _PATROL_AMP**0.25
    t = n = e = psi = along = 0.0
    truth = [(t, n, e, psi)]
    steps: list[tuple[float, float]] = []  # (end time, turn in deg)
    while t < duration_s:
        turning = along >= 250.0
        for _ in range(12 if turning else 1):
            if turning:
                psi = (psi + math.radians(15.0)) % (2 * math.pi)
            n += length * math.cos(psi)
            e += length * math.sin(psi)
            t += _PATROL_STEP_S
            truth.append((t, n, e, psi))
            steps.append((t, 15.0 if turning else 0.0))
        along = 0.0 if turning else along + length
    track = np.array(truth)
    uplinks = []
    start = 0.0
    fixes = iter(enumerate(fix_times_s))
    index, t_fix = next(fixes)
    while start < duration_s:
        span = 5.0 if start < 120.0 else 30.0
        groups: list[list[tuple[float, float]]] = []
        for step in (s for s in steps if start < s[0] <= start + span + 1e-9):
            if step[1] != 0.0 or not groups or groups[-1][-1][1] != 0.0:
                groups.append([step])  # a turning step is a segment of its own
            else:
                groups[-1].append(step)
        segments = tuple(
            Segment(len(g), len(g) * _PATROL_STEP_S, _PATROL_AMP,
                    round(sum(turn for _, turn in g) + 0.3 * len(g) * _PATROL_STEP_S, 2))
            for g in groups)
        fix = None
        if start < t_fix <= start + span:
            _, fn, fe, heading = track[np.searchsorted(track[:, 0], t_fix, side="right") - 1]
            rng = np.random.default_rng(int(t_fix))
            fn, fe = fn + rng.normal(0, 2.5), fe + rng.normal(0, 2.5)
            course = math.degrees(heading) + rng.normal(0, 3.0)
            if index == outlier[0]:
                fn += outlier[1] * math.cos(math.radians(outlier[2]))
                fe += outlier[1] * math.sin(math.radians(outlier[2]))
            lat, lon = frame.to_geodetic(fn, fe)
            fix = Fix(round(t_fix - start, 1), lat, lon, int(frame.alt0_m), 2.5,
                      round(course % 360.0, 2) % 360.0, 4)
            index, t_fix = next(fixes, (-1, math.inf))
        uplinks.append(Uplink(t0=t_start + int(start), segments=segments, fix=fix))
        start += span
    return uplinks, track[:, :3]


def patrol_with_multipath(frame: LocalFrame = FRAME, t_start: int = T_START
                          ) -> tuple[list[Uplink], np.ndarray, list[float], int]:
    """The patrol with 35 m of multipath at its second sparse fix (363 s), after 240 s of dead
    reckoning: (uplinks, truth, the sparse fix times, the outlier's index among all fixes). The
    filter accepts it and withdraws it at the second good fix after it (docs/fusion.md,
    "Withdrawing an accepted fix"; tests/fusion/test_ekf.py)."""
    dense = [5.0 * k + 2.5 for k in range(24)]
    sparse = [123.0 + 240.0 * k for k in range(14)]
    outlier = len(dense) + 1
    uplinks, truth = patrol(3480.0, dense + sparse, (outlier, 35.0, 270.0), frame, t_start)
    return uplinks, truth, sparse, outlier
