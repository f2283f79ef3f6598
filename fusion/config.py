"""Tuning of the per-badge EKF (FUSION.md): process noise, initial uncertainty, gating, timing.

All numbers are 1-sigma values in the units their names say. They are meant to be honest for the
badge's sensors (the simulator of ``fusion.simulator`` emulates at least these errors), so that the
95 % circle the filter reports holds the true position about 95 % of the time.

Process noise (Q, diagonal) has a per-step and a per-time part, so the covariance keeps growing
while a wearer stands still (no steps) and a stale position is never reported as precise:
- position: ``step_position_sigma_m`` per step (step-length scatter ~4 % and the walking direction
  swaying around the badge heading, both not accumulating in the model otherwise) plus a random
  walk ``position_sigma_m_per_sqrt_s`` per sqrt(second) (shuffling, leaning, undetected steps);
- heading: ``step_heading_sigma_deg`` per step (gyro white noise integrated over a step) plus
  ``heading_sigma_deg_per_sqrt_s`` per sqrt(second);
- gyro bias b_z: random walk ``gyro_bias_sigma_deg_s_per_sqrt_s`` per sqrt(second);
- step-constant error dK: random walk ``step_constant_sigma_per_step`` per step.

Additions beyond FUSION.md's model (state unchanged; docs/fusion.md, "Model additions"):
- zero-angular-rate update (ZARU): a stand's (consecutive 0-step segments, across uplinks)
  raw gyro integral is b_z * duration plus the body's rotation in place, so it is a
  pseudo-measurement of b_z with the body-rotation variance ``zaru_rotation_sigma_deg``^2, once
  per stand when the wearer walks again; a chi-square gate (1 dof, ``zaru_gate_probability``)
  on each segment and on the stand rejects turns in place;
- step-style change: when a walking segment's mean A^(1/4) differs from the recent walking by
  more than ``style_change_threshold`` (relative), dK gets process noise
  ``min(style_change_k_gain * K * relative change, style_change_max_k_sigma)`` (1 sigma): the
  Weinberg constant changes with the step style (FUSION.md), so the next fix may re-learn it;
- step constant per style (``style_memory``): at a change the old style's dK and variance are
  stored by its A^(1/4), and a return to a stored style applies them as a measurement of dK;
- turn-induced position noise: protocol v1 spreads a segment's heading increment evenly over
  its steps although the turn may sit anywhere in it; per segment the position variance grows
  by ``turn_position_noise_scale * (net turn * segment length)^2 / 12`` per axis (the turn's
  position uniform within the segment), spread over the segment's steps;
- a fix's course in a turn: its variance grows by (``course_lag_s`` * turn rate)^2 (the
  receiver's course is the motion over the last second) and by net turn^2 * u (1 - u) at
  fraction u of the segment (the even spreading again, ``turn_course_noise_scale``);
- a fix whose course alone fails the gate is applied without its course when its position
  passes the 2-dof gate of ``course_drop_position_gate_probability``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

from fusion.uplink import SEGMENT_HEADING_LIMIT_DEG


@functools.lru_cache(maxsize=64)
def chi2_quantile(probability: float, dof: int) -> float:
    """Chi-square quantile for 1, 2 or 3 degrees of freedom, without SciPy.

    CDF(2 dof) = 1 - exp(-x/2) (closed form inverse); CDF(1 dof) = erf(sqrt(x/2)) and
    CDF(3 dof) = erf(sqrt(x/2)) - sqrt(2x/pi)·exp(-x/2), inverted by bisection (monotone, 200
    halvings reach float precision).
    """
    if not 0.0 < probability < 1.0:
        raise ValueError("probability must be in (0, 1)")
    if dof == 2:
        return -2.0 * math.log1p(-probability)
    if dof not in (1, 3):
        raise ValueError("only 1, 2 or 3 degrees of freedom are needed by the gates")
    low, high = 0.0, 200.0
    for _ in range(200):
        mid = 0.5 * (low + high)
        cdf = math.erf(math.sqrt(mid / 2.0))
        if dof == 3:
            cdf -= math.sqrt(2.0 * mid / math.pi) * math.exp(-mid / 2.0)
        if cdf < probability:
            low = mid
        else:
            high = mid
    return 0.5 * (low + high)


@dataclass(frozen=True)
class FilterConfig:
    """Configuration of ``fusion.ekf.BadgeFilter`` (frozen: one config object per filter run)."""

    # Weinberg step model d = (K - dK) * A^(1/4) (FUSION.md); the thesis' K for its data.
    k_nominal: float = 0.5

    # Process noise, see the module docstring.
    step_position_sigma_m: float = 0.1  # incl. 1 % missed + 1 % extra steps (~0.1 m/step)
    position_sigma_m_per_sqrt_s: float = 0.02
    step_heading_sigma_deg: float = 0.08
    heading_sigma_deg_per_sqrt_s: float = 0.02
    gyro_bias_sigma_deg_s_per_sqrt_s: float = 0.0005  # tuned with bench/accuracy.py
    step_constant_sigma_per_step: float = 0.0006  # 0.0012 before the step-style detector took style changes

    # Initial uncertainty of the states no fix observes (FUSION.md: "large P0 for b_z and dK").
    initial_gyro_bias_sigma_deg_s: float = 1.0
    initial_step_constant_sigma: float = 0.1
    # Heading variance while no course was ever seen; the filter does not linearise through it
    # (see docs/fusion.md, "initialisation without a course").
    unknown_heading_sigma_deg: float = 180.0

    # Measurement guards: the receiver's own accuracies are used, floored so a zero never makes R
    # singular or a fix infinitely trusted.
    min_position_sigma_m: float = 0.5
    min_course_sigma_deg: float = 1.0
    course_sigma_when_unknown_deg: float = 20.0  # course given without cacc

    # Chi-square innovation gate and re-initialisation after consecutive rejections.
    gate_probability: float = 0.999
    reinit_after_rejections: int = 3
    # ... or after this many while the position rests on its (re-)initialising fix alone (no fix
    # accepted since): one fix against the one rejecting it (docs/fusion.md "A multipath origin").
    reinit_after_rejections_of_origin: int = 1
    # A fix failing the gate with its course is applied without it when its position alone
    # passes this stricter 2-dof gate (a course taken in a turn; docs/fusion.md).
    course_drop_position_gate_probability: float = 0.99
    # At a rejected fix, test whether the last accepted sparse fix (more than this many seconds
    # after the fix before it) was the outlier instead: a copy of the filter without it is
    # carried along, and the filter continues from the copy when the copy explains the fixes
    # since better (docs/fusion.md, "Withdrawing an accepted fix"); 0 disables.
    withdraw_min_gap_s: float = 30.0
    # ... judged at the withdraw_after_rejections-th fix since it that the gate rejects: with one,
    # which of two fixes is the outlier is a coin toss when the copy's prior is wide.
    withdraw_after_rejections: int = 2
    # The receiver's course is the motion over the last second: in a turn it lags the heading by
    # about this much times the turn rate (added to the course variance; 0 disables).
    course_lag_s: float = 0.5
    # Course variance from protocol v1's even spreading of a segment's turn (net turn^2 u (1-u)
    # at fraction u of the segment; docs/fusion.md); 0 disables.
    turn_course_noise_scale: float = 1.0

    # Zero-angular-rate update on standing segments (see the module docstring). The sigma is the
    # body's rotation in place over one segment (trunk sway, shifting weight), not the gyro noise
    # (the config's own heading noise over the segment is added to it).
    zero_rate_update: bool = True
    zaru_rotation_sigma_deg: float = 3.0
    zaru_min_duration_s: float = 2.0  # shorter stands: pauses between steps, no info
    zaru_gate_probability: float = 0.99

    # Step-style change (see the module docstring); gain 0 disables it.
    style_change_k_gain: float = 2.0  # dK sigma per relative change of A^(1/4), times K
    style_change_threshold: float = 0.04  # relative change of A^(1/4) that marks a new style
    style_change_max_k_sigma: float = 0.07  # cap: K differs by at most ~0.11 between styles
    style_change_min_steps: int = 4  # shorter segments only feed the reference
    style_reference_steps: float = 20.0  # the reference A^(1/4) follows about this many steps
    # Step constant remembered per style (docs/fusion.md, "Model additions"): a return to a
    # style restores its learnt dK as a measurement.
    style_memory: bool = True

    # Turn-induced position noise (see the module docstring); 0 disables it.
    turn_position_noise_scale: float = 0.5
    # Place a segment's turn where protocol v1's closing rule puts it instead of spreading it
    # evenly over the steps: after the last step of a segment the +-15 deg rule closed, before
    # the first step of the segment that follows one in the same uplink (docs/fusion.md,
    # "Walked distance"). Off in real time; the distance replay (``fusion.distance``) sets it.
    segment_turn_place: bool = False

    # Noise learnt per badge (docs/fusion.md, "Noise learnt per badge"): the ratio of a fix's
    # true error to its reported hacc, by the variational-Bayes update of Sarkka & Nummenmaa
    # 2009 with exponential forgetting per fix, bounded. ``hacc_scale`` is the prior ratio (and
    # the fixed one when ``adapt_noise`` is False).
    adapt_noise: bool = True
    hacc_scale: float = 1.0
    noise_forgetting: float = 0.99  # per fix: a memory of about 100 fixes
    noise_prior_fixes: float = 3.0  # weight of the prior, in fixes
    # each fix counts for its share of information about the scale (docs/fusion.md)
    noise_information_weighting: bool = True
    # the prior scale and the learnt one averaged by their posterior probabilities (the evidence
    # that the prior is wrong; docs/fusion.md, "Noise learnt per badge")
    noise_model_averaging: bool = True
    hacc_scale_min: float = 0.4
    hacc_scale_max: float = 3.0

    # Timing (protocol v1: t0 is whole seconds, so up to 1 s of mismatch is continuity).
    apply_fix_at_own_time: bool = True  # False = the thesis configuration
    continuity_tolerance_s: float = 1.0
    max_walking_speed_m_s: float = 2.0  # bound on movement during lost uplinks
    gap_heading_sigma_deg_per_sqrt_s: float = 3.0  # unknown turns during lost uplinks

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if isinstance(value, float) and (not math.isfinite(value) or value < 0.0):
                raise ValueError(f"{name} must be a finite non-negative number, got {value}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError("gate_probability must be in (0, 1)")
        if self.reinit_after_rejections < 1:
            raise ValueError("reinit_after_rejections must be >= 1")
        if self.reinit_after_rejections_of_origin < 1:
            raise ValueError("reinit_after_rejections_of_origin must be >= 1")
        if self.withdraw_after_rejections < 1 or self.withdraw_min_gap_s < 0.0:
            raise ValueError("withdraw_after_rejections must be >= 1, withdraw_min_gap_s >= 0")
        if self.min_position_sigma_m <= 0.0 or self.min_course_sigma_deg <= 0.0:
            raise ValueError("measurement sigma floors must be positive")
        if not 0.0 <= self.course_drop_position_gate_probability < 1.0:
            raise ValueError("course_drop_position_gate_probability must be in [0, 1)")
        if not 0.0 < self.zaru_gate_probability < 1.0:
            raise ValueError("zaru_gate_probability must be in (0, 1)")
        if self.zaru_rotation_sigma_deg <= 0.0:
            raise ValueError("zaru_rotation_sigma_deg must be positive")
        if not 0.0 < self.noise_forgetting <= 1.0 or self.noise_prior_fixes <= 0.0:
            raise ValueError("noise_forgetting must be in (0, 1], noise_prior_fixes positive")
        if not 0.0 < self.hacc_scale_min <= self.hacc_scale <= self.hacc_scale_max:
            raise ValueError("hacc_scale bounds must be positive and hold the prior")
        if self.style_change_min_steps < 1 or self.style_reference_steps <= 0.0:
            raise ValueError("style_change_min_steps and style_reference_steps must be positive")

    @property
    def gate_threshold_3dof(self) -> float:
        """NIS threshold for position + course fixes (p = 0.999 -> 16.27)."""
        return chi2_quantile(self.gate_probability, 3)

    @property
    def gate_threshold_2dof(self) -> float:
        """NIS threshold for position-only fixes (p = 0.999 -> 13.82)."""
        return chi2_quantile(self.gate_probability, 2)

    def kernel_parameters(self) -> npt.NDArray[np.float64]:
        """The numbers the compiled kernel needs, in SI units and variances (see ``fusion._kernel``).

        Shared per config (cached): callers must not modify the returned array.
        """
        return _kernel_parameters(self)


@functools.lru_cache(maxsize=64)
def _kernel_parameters(config: FilterConfig) -> npt.NDArray[np.float64]:
    """Body of FilterConfig.kernel_parameters (cached on the frozen, hashable config)."""
    deg = math.pi / 180.0
    params = np.zeros(N_PARAMS, dtype=np.float64)
    params[P_K] = config.k_nominal
    params[P_Q_POS_STEP] = config.step_position_sigma_m**2
    params[P_Q_POS_S] = config.position_sigma_m_per_sqrt_s**2
    params[P_Q_PSI_STEP] = (config.step_heading_sigma_deg * deg) ** 2
    params[P_Q_PSI_S] = (config.heading_sigma_deg_per_sqrt_s * deg) ** 2
    params[P_Q_BIAS_S] = (config.gyro_bias_sigma_deg_s_per_sqrt_s * deg) ** 2
    params[P_Q_DK_STEP] = config.step_constant_sigma_per_step**2
    params[P_P0_BIAS] = (config.initial_gyro_bias_sigma_deg_s * deg) ** 2
    params[P_P0_DK] = config.initial_step_constant_sigma**2
    params[P_P0_PSI_UNKNOWN] = (config.unknown_heading_sigma_deg * deg) ** 2
    params[P_GATE3] = config.gate_threshold_3dof
    params[P_GATE2] = config.gate_threshold_2dof
    params[P_REINIT_N] = float(config.reinit_after_rejections)
    params[P_REINIT_ORIGIN_N] = float(config.reinit_after_rejections_of_origin)
    params[P_OWN_TIME] = 1.0 if config.apply_fix_at_own_time else 0.0
    params[P_TOLERANCE] = config.continuity_tolerance_s
    params[P_VMAX] = config.max_walking_speed_m_s
    params[P_Q_PSI_GAP_S] = (config.gap_heading_sigma_deg_per_sqrt_s * deg) ** 2
    params[P_ZARU_ON] = 1.0 if config.zero_rate_update else 0.0
    params[P_ZARU_VAR] = (config.zaru_rotation_sigma_deg * deg) ** 2
    params[P_ZARU_MIN_S] = config.zaru_min_duration_s
    params[P_ZARU_GATE] = chi2_quantile(config.zaru_gate_probability, 1)
    params[P_STYLE_SIGMA_PER_REL] = config.style_change_k_gain * config.k_nominal
    params[P_STYLE_THRESHOLD] = config.style_change_threshold
    params[P_STYLE_MAX_SIGMA] = config.style_change_max_k_sigma
    params[P_STYLE_MIN_STEPS] = float(config.style_change_min_steps)
    params[P_STYLE_REF_STEPS] = config.style_reference_steps
    params[P_TURN_SCALE] = config.turn_position_noise_scale
    params[P_COURSE_LAG_S] = config.course_lag_s
    params[P_TURN_COURSE_SCALE] = config.turn_course_noise_scale
    params[P_WITHDRAW_GAP_S] = config.withdraw_min_gap_s
    params[P_WITHDRAW_N] = float(config.withdraw_after_rejections)
    params[P_GATE_COURSE_DROP] = (
        chi2_quantile(config.course_drop_position_gate_probability, 2)
        if config.course_drop_position_gate_probability > 0.0 else -1.0
    )
    params[P_ADAPT] = 1.0 if config.adapt_noise else 0.0
    params[P_R_SCALE0] = config.hacc_scale**2
    params[P_FORGET] = config.noise_forgetting
    params[P_PRIOR_N] = config.noise_prior_fixes
    params[P_R_SCALE_MIN] = config.hacc_scale_min**2
    params[P_R_SCALE_MAX] = config.hacc_scale_max**2
    params[P_NOISE_WEIGHTING] = 1.0 if config.noise_information_weighting else 0.0
    params[P_NOISE_AVERAGING] = 1.0 if config.noise_model_averaging else 0.0
    params[P_STYLE_MEMORY] = 1.0 if config.style_memory else 0.0
    params[P_TURN_PLACE] = 1.0 if config.segment_turn_place else 0.0
    # a hair below the limit: the increment is sent at 0.01 deg
    params[P_CLOSE_TURN_RAD] = (SEGMENT_HEADING_LIMIT_DEG - 0.005) * deg
    return params


# Layout of FilterConfig.kernel_parameters() (shared with fusion._kernel).
P_K = 0
P_Q_POS_STEP = 1
P_Q_POS_S = 2
P_Q_PSI_STEP = 3
P_Q_PSI_S = 4
P_Q_BIAS_S = 5
P_Q_DK_STEP = 6
P_P0_BIAS = 7
P_P0_DK = 8
P_P0_PSI_UNKNOWN = 9
P_GATE3 = 10
P_GATE2 = 11
P_REINIT_N = 12
P_OWN_TIME = 13
P_TOLERANCE = 14
P_VMAX = 15
P_Q_PSI_GAP_S = 16
P_ZARU_ON = 17
P_ZARU_VAR = 18
P_ZARU_MIN_S = 19
P_ZARU_GATE = 20
P_STYLE_SIGMA_PER_REL = 21
P_STYLE_THRESHOLD = 22
P_STYLE_MIN_STEPS = 23
P_STYLE_REF_STEPS = 24
P_TURN_SCALE = 25
P_GATE_COURSE_DROP = 26  # < 0: never drop a course, reject the whole fix
P_COURSE_LAG_S = 27
P_TURN_COURSE_SCALE = 28
P_STYLE_MAX_SIGMA = 29
P_ADAPT = 30
P_R_SCALE0 = 31
P_FORGET = 32
P_PRIOR_N = 33
P_R_SCALE_MIN = 34
P_R_SCALE_MAX = 35
P_STYLE_MEMORY = 36
P_NOISE_WEIGHTING = 37
P_TURN_PLACE = 38
P_CLOSE_TURN_RAD = 39
P_WITHDRAW_GAP_S = 40  # 0: no withdrawal
P_WITHDRAW_N = 41
P_REINIT_ORIGIN_N = 42
P_NOISE_AVERAGING = 43
N_PARAMS = 44
