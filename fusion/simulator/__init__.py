"""Ground-truth walks and emulated Smart Badge sensing, deterministic from a seed.

A :class:`Scenario` describes *what* happens (a waypoint path with stops, step styles over time,
the GNSS and uplink schedules, the sensors' error magnitudes); :func:`simulate` draws a wearer and
the sensor errors from ``numpy.random.Generator(PCG64(seed))`` and returns the uplinks the badge
would send (``fusion.uplink`` records) together with the ground truth. One module per concept:

- ``scenario``: the description (legs, schedules, step styles); ``sensor_model``: error magnitudes;
  ``profiles``: the sensor sweep (low, nominal, high, mixed);
- ``truth``: the wearer and the true steps; ``sensing``: the badge's clock, steps, gyro, segments
  and payload packing; ``gnss``: the receiver's attempts and fixes;
- ``simulation``: one walk put together; ``scenarios``: the canned walks; ``on_request``: fixes on
  a schedule and on request from the same draws.

Details: ``docs/simulator.md``.
"""

from fusion.simulator.gnss import FixTruth
from fusion.simulator.on_request import GnssAttempts, simulate_gnss_attempts
from fusion.simulator.scenario import (
    STEP_STYLES,
    STYLE_NAMES,
    Leg,
    Phase,
    Scenario,
    Stand,
    StepStyle,
    StylePhase,
    Walk,
)
from fusion.simulator.scenarios import (
    FLEET_AISLE_SPACING_M,
    FLEET_FACILITY_HALF_SIZE_M,
    fleet_scenario,
    shift_scenario,
    thesis_scenario,
)
from fusion.simulator.sensor_model import SensorModel
from fusion.simulator.simulation import SimulatedWalk, simulate
from fusion.simulator.truth import Truth, Wearer
from fusion.uplink import MAX_PAYLOAD_BYTES

__all__ = [
    "FLEET_AISLE_SPACING_M",
    "FLEET_FACILITY_HALF_SIZE_M",
    "MAX_PAYLOAD_BYTES",
    "STEP_STYLES",
    "STYLE_NAMES",
    "FixTruth",
    "GnssAttempts",
    "Leg",
    "Phase",
    "Scenario",
    "SensorModel",
    "SimulatedWalk",
    "Stand",
    "StepStyle",
    "StylePhase",
    "Truth",
    "Walk",
    "Wearer",
    "fleet_scenario",
    "shift_scenario",
    "simulate",
    "simulate_gnss_attempts",
    "thesis_scenario",
]
