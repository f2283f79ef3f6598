"""Sensor profiles: badges and wearers from much better to much worse than ``SensorModel()``.

The filter is tuned on ``nominal`` (``SensorModel()``); the other profiles test whether what it
learns per badge holds on sensors it was not tuned for (issue #9):

- ``low``: gyro turn-on bias 0.05-0.2 deg/s, sway 0.5 deg, step-length scatter 1 %, GNSS error
  sigma 0.6 x the reported hacc;
- ``nominal``: ``SensorModel()``;
- ``high``: bias 0.2-1 deg/s, step scatter 8 %, sway 3 deg, 1.5x the gyro noise, GNSS sigma 1-2 x
  hacc (drawn per badge), 5 % multipath outliers of 20-80 m, 5 % failed fixes;
- ``mixed``: each magnitude drawn per badge, uniformly between its ``low`` and ``high`` value.

The reported hacc is drawn as in every profile (uniform 2-5 m), so it never reveals the scale of
the true error. Per-badge draws come from a stream of their own (``PCG64([seed, 0x5E45])``): the
walk's own draws of a seed are the same in every profile.
"""

from __future__ import annotations

import dataclasses
import math

from numpy.random import PCG64, Generator

from fusion.simulator.scenario import Scenario
from fusion.simulator.sensor_model import SensorModel

PROFILE_NAMES: tuple[str, ...] = ("low", "nominal", "high", "mixed")

_NOMINAL = SensorModel()
LOW = dataclasses.replace(
    _NOMINAL,
    gyro_bias_min_deg_s=0.05,
    gyro_bias_max_deg_s=0.2,
    sway_sigma_deg=0.5,
    step_length_sigma=0.01,
    gnss_sigma_scale=0.6,
)
HIGH = dataclasses.replace(
    _NOMINAL,
    gyro_bias_min_deg_s=0.2,
    gyro_bias_max_deg_s=1.0,
    gyro_arw_deg_per_sqrt_s=1.5 * _NOMINAL.gyro_arw_deg_per_sqrt_s,
    sway_sigma_deg=3.0,
    step_length_sigma=0.08,
    gnss_sigma_scale=2.0,  # upper end: drawn per badge in [1, 2]
    outlier_rate=0.05,
    outlier_min_m=20.0,
    outlier_max_m=80.0,
    fix_failure_rate=0.05,
)
_HIGH_GNSS_SCALE_MIN = 1.0
# Magnitudes that differ between the ends of the sweep (``mixed`` draws each of them).
_SWEPT = (
    "gyro_bias_max_deg_s",
    "gyro_arw_deg_per_sqrt_s",
    "sway_sigma_deg",
    "step_length_sigma",
    "gnss_sigma_scale",
    "outlier_rate",
    "outlier_max_m",
    "fix_failure_rate",
)

#: Every sensor and GNSS error off: no gyro bias, drift or noise, no sway, step-length or
#: amplitude scatter, no amplitude noise, missed or extra steps, exact fixes and courses, no
#: outliers or failed fixes. Not a profile of the sweep: a check of the filter's model, since
#: on such a walk the badge's steps are the truth's one to one and what is left of an error is
#: a mismatch between the model and what the simulated badge does (docs/fusion.md, "Walked
#: distance").
NOISE_FREE = SensorModel(
    gyro_bias_min_deg_s=0.0, gyro_bias_max_deg_s=0.0, gyro_bias_drift_deg_s_per_sqrt_s=0.0,
    gyro_arw_deg_per_sqrt_s=0.0, sway_sigma_deg=0.0, step_length_sigma=0.0,
    amplitude_variation_sigma=0.0, amplitude_noise_sigma=0.0, step_period_sigma=0.0,
    missed_step_rate=0.0, extra_step_rate=0.0, gnss_sigma_scale=0.0, course_sigma_deg=0.0,
    outlier_rate=0.0, fix_failure_rate=0.0,
)


def noise_free(scenario: Scenario) -> Scenario:
    """``scenario`` with ``NOISE_FREE`` sensors and a wearer who neither sways nor turns while
    standing (the body's rotation in place is behaviour, not a sensor error, but a model check
    wants it off too)."""
    return dataclasses.replace(scenario, sensors=NOISE_FREE, stand_sway_sigma_deg=0.0,
                               stand_turn_probability=0.0)


def sensor_profile(name: str, seed: int) -> SensorModel:
    """The sensors of badge ``seed`` in profile ``name`` (deterministic)."""
    rng = Generator(PCG64([seed, 0x5E45]))
    if name == "nominal":
        return _NOMINAL
    if name == "low":
        return LOW
    if name == "high":
        scale = float(rng.uniform(_HIGH_GNSS_SCALE_MIN, HIGH.gnss_sigma_scale))
        return dataclasses.replace(HIGH, gnss_sigma_scale=scale)
    if name == "mixed":
        drawn: dict[str, float] = {}
        for field in _SWEPT:
            low, high = getattr(LOW, field), getattr(HIGH, field)
            drawn[field] = float(rng.uniform(min(low, high), max(low, high)))
        # The turn-on bias range scales with its upper end (low 0.05-0.2, high 0.2-1).
        drawn["gyro_bias_min_deg_s"] = drawn["gyro_bias_max_deg_s"] / 4.0
        return dataclasses.replace(_NOMINAL, **drawn)
    raise ValueError(f"unknown sensor profile {name!r}; expected one of {PROFILE_NAMES}")


def step_position_sigma_m(sensors: SensorModel, step_length_m: float) -> float:
    """Per-step position noise these sensors cause (the filter's ``step_position_sigma_m``):
    length scatter and sway across the step, and the 1-2 % missed or extra steps (a whole step
    length each, as variance rate * length^2)."""
    sway_rad = math.radians(sensors.sway_sigma_deg)
    miss_rate = sensors.missed_step_rate + sensors.extra_step_rate
    return step_length_m * math.sqrt(sensors.step_length_sigma**2 + sway_rad**2 + miss_rate)
