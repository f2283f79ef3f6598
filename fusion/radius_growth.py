"""How fast a badge's 95 % radius grows while its wearer walks, from the filter's covariance.

Between fixes the filter dead-reckons and its position covariance grows; what it grows from is
in P itself: a heading error turns every further metre into cross-track error, a gyro-bias error
makes that heading error grow with time, a step-constant error scales every step. Walking on at
speed v along the current heading psi for tau seconds, the linearised dead reckoning of
``fusion.ekf`` (N += d cos psi, E += d sin psi, psi += (omega - b_z) dt, d = (K - dK) A^(1/4))
moves the position error by

    dp(tau) = dp0 + v tau c dpsi0 - (v tau^2 / 2) c db - (v tau / K) a ddK,

with a = (cos psi, sin psi) the direction of walking and c = (-sin psi, cos psi) across it, so
P_pos(tau) = J P J^T + Q(tau), J the 2x5 Jacobian of that line and Q(tau) the filter's own
process noise integrated over the walk (``fusion.config``): per-step and per-second position
noise, heading noise (cross-track variance v^2 q_psi tau^3 / 3), gyro-bias random walk
(v^2 q_b tau^5 / 20) and step-constant noise ((v / K)^2 q_K tau^3 / 3 along track). While the
wearer stands the radius does not grow (no steps; the per-second position random walk adds a
few decimetres an hour), so a prediction is in walking seconds. The prediction walks straight
on: the filter's turn-induced noise at corners is not in it (it predicts the radius within a
factor 1.6 over 60-180 s of the thesis walk, tests/fusion/test_gnss_policy.py).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from fusion import _kernel as K
from fusion.config import FilterConfig

FloatArray = npt.NDArray[np.float64]


def predicted_radius_m(
    p: FloatArray, heading_rad: float, speed_m_s: float, step_rate_hz: float, walking_s: float,
    config: FilterConfig,
) -> float:
    """The 95 % radius after ``walking_s`` more seconds of walking, from covariance ``p`` (5x5)."""
    tau = walking_s
    v = speed_m_s
    along = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    across = np.array([-math.sin(heading_rad), math.cos(heading_rad)])
    jacobian = np.zeros((2, 5))
    jacobian[:, 0:2] = np.eye(2)
    jacobian[:, 2] = v * tau * across
    jacobian[:, 3] = -0.5 * v * tau * tau * across
    jacobian[:, 4] = -(v * tau / config.k_nominal) * along
    grown = jacobian @ p @ jacobian.T

    steps = step_rate_hz * tau
    q_heading = (math.radians(config.step_heading_sigma_deg) ** 2 * step_rate_hz
                 + math.radians(config.heading_sigma_deg_per_sqrt_s) ** 2)  # rad^2/s
    q_bias = math.radians(config.gyro_bias_sigma_deg_s_per_sqrt_s) ** 2  # (rad/s)^2/s
    q_k = config.step_constant_sigma_per_step**2 * step_rate_hz  # 1/s
    isotropic = config.step_position_sigma_m**2 * steps + config.position_sigma_m_per_sqrt_s**2 * tau
    cross = v * v * (q_heading * tau**3 / 3.0 + q_bias * tau**5 / 20.0)
    along_track = (v / config.k_nominal) ** 2 * q_k * tau**3 / 3.0
    grown += isotropic * np.eye(2) + cross * np.outer(across, across) + along_track * np.outer(along, along)
    return float(K.radius95(grown[0, 0], grown[0, 1], grown[1, 1]))


def walking_time_to_radius_s(
    p: FloatArray, heading_rad: float, speed_m_s: float, step_rate_hz: float, target_m: float,
    config: FilterConfig, horizon_s: float = 7200.0,
) -> float:
    """Walking seconds until the 95 % radius reaches ``target_m`` (0 if it already has,
    ``horizon_s`` if it does not within it). The radius grows monotonically with tau, so
    bisection finds the crossing."""
    def radius(tau_s: float) -> float:
        return predicted_radius_m(p, heading_rad, speed_m_s, step_rate_hz, tau_s, config)

    if radius(0.0) >= target_m:
        return 0.0
    if radius(horizon_s) < target_m:
        return horizon_s
    low, high = 0.0, horizon_s
    while high - low > 1.0:
        middle = 0.5 * (low + high)
        if radius(middle) >= target_m:
            high = middle
        else:
            low = middle
    return high
