"""Every error magnitude of a simulated badge and its receiver, in one record."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class SensorModel:
    """Error magnitudes; the defaults are the issue's minimum ("at least as large as")."""

    gyro_bias_min_deg_s: float = 0.2  # turn-on bias |b|, uniform between min and max, either sign
    gyro_bias_max_deg_s: float = 0.8
    gyro_bias_drift_deg_s_per_sqrt_s: float = 0.0003  # slow random walk: 0.018 deg/s per sqrt(h)
    # Gyro white noise as angle random walk: 0.05 deg per step at 2 steps/s (and while standing).
    gyro_arw_deg_per_sqrt_s: float = 0.05 * math.sqrt(2.0)
    sway_sigma_deg: float = 2.0  # walking direction vs badge heading, per step, not accumulating
    step_length_sigma: float = 0.04  # relative, step to step, not explained by the amplitude
    amplitude_variation_sigma: float = 0.08  # natural log-amplitude scatter (explains length)
    amplitude_noise_sigma: float = 0.05  # relative measurement noise of the amplitude
    step_period_sigma: float = 0.03  # relative scatter of the step period
    missed_step_rate: float = 0.01
    extra_step_rate: float = 0.01
    wearer_k_min: float = 0.44
    wearer_k_max: float = 0.58
    hacc_min_m: float = 2.0  # reported hacc, uniform
    hacc_max_m: float = 5.0
    # True per-axis error sigma of a fix = this times its reported hacc: a receiver's hacc is its
    # own estimate, right in relative terms (a worse fix reports a larger hacc) but not in scale.
    gnss_sigma_scale: float = 1.0
    course_sigma_deg: float = 4.0
    course_min_speed_m_s: float = 0.3  # slower than this over the last second: no course
    outlier_rate: float = 0.02
    outlier_min_m: float = 20.0
    outlier_max_m: float = 50.0
    fix_failure_rate: float = 0.03
    tracking_ttff_max_s: float = 0.9  # fix latency when the receiver stays on (interval <= 5 s)
    duty_ttff_min_s: float = 1.0  # hot start after a duty-cycled sleep
    duty_ttff_max_s: float = 6.0
    alt_sigma_m: float = 4.0
    battery_drain_pct_per_h_min: float = 1.0
    battery_drain_pct_per_h_max: float = 3.0
