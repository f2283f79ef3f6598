"""The badge's energy budget: what a GNSS fix, an uplink and an hour of sleep cost its battery.

GNSS is the badge's largest variable cost and the reason it dead-reckons; the accuracy a
facility asks for is paid in fixes, and fixes in battery days. This model turns a badge's
activity (fixes with the time since the previous one, uplinks with their payload length and
data rate) into charge drawn from the battery, so a GNSS policy can be compared in days of
battery rather than in fixes per hour. Every default is a datasheet figure or a stated
assumption; docs/energy.md gives the sources and the arithmetic.

Charge, not energy: the badge's parts hang on one regulated rail fed by the cell through a
linear regulator, so a part's current is drawn from the cell as it is and the cell's capacity in
mAh is the budget (``mA_s`` = milliampere-seconds, 3600 mA_s = 1 mAh).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum

SECONDS_PER_HOUR = 3600.0
SECONDS_PER_DAY = 86400.0
LORAWAN_OVERHEAD_BYTES = 13  # MHDR 1 + FHDR 7 (no FOpts) + FPort 1 + MIC 4 (LoRaWAN 1.0.x, 4.3)


class GnssStart(Enum):
    """What the receiver still knows when it is woken for a fix (u-blox terminology)."""

    TRACKING = "tracking"  # never switched off: the next 1 Hz solution
    HOT = "hot"  # ephemerides, time and position valid
    WARM = "warm"  # ephemerides expired, almanac and time valid
    COLD = "cold"  # nothing valid: first fix, or after a long time off


@dataclass(frozen=True, slots=True)
class GnssReceiver:
    """A duty-cycled GNSS receiver; defaults: u-blox M10 class (MAX-M10S, docs/energy.md).

    A fix costs ``acquisition_current_ma`` for the start's time to first fix plus
    ``settle_s`` (the firmware keeps the receiver on until hacc settles; with the hot start this
    is the simulator's 1-6 s duty-cycled fix latency, mean 3.5 s). Intervals up to
    ``tracking_max_interval_s`` keep the receiver on, tracking, between fixes.
    """

    acquisition_current_ma: float = 12.0
    tracking_current_ma: float = 9.0
    backup_current_ua: float = 35.0  # hardware backup (V_BCKP: RTC + battery-backed RAM)
    hot_ttff_s: float = 1.0
    warm_ttff_s: float = 25.0
    cold_ttff_s: float = 29.0
    settle_s: float = 2.5
    hot_valid_s: float = 4.0 * SECONDS_PER_HOUR  # broadcast ephemeris validity
    warm_valid_s: float = 7.0 * SECONDS_PER_DAY  # almanac and RTC good enough for a warm start
    tracking_max_interval_s: float = 5.0

    def start(self, since_last_fix_s: float | None) -> GnssStart:
        """The start a fix gets ``since_last_fix_s`` after the previous one (None: first fix)."""
        if since_last_fix_s is None or since_last_fix_s > self.warm_valid_s:
            return GnssStart.COLD
        if since_last_fix_s <= self.tracking_max_interval_s:
            return GnssStart.TRACKING
        if since_last_fix_s <= self.hot_valid_s:
            return GnssStart.HOT
        return GnssStart.WARM

    def on_time_s(self, since_last_fix_s: float | None) -> float:
        """Seconds the receiver is on for this fix (acquisition or, tracking, the interval)."""
        start = self.start(since_last_fix_s)
        if start is GnssStart.TRACKING:
            assert since_last_fix_s is not None
            return since_last_fix_s
        ttff_s = {GnssStart.HOT: self.hot_ttff_s, GnssStart.WARM: self.warm_ttff_s,
                  GnssStart.COLD: self.cold_ttff_s}[start]
        return ttff_s + self.settle_s

    def fix_charge_mA_s(self, since_last_fix_s: float | None) -> float:
        """Charge of one fix above the backup current the receiver draws all the time."""
        on_s = self.on_time_s(since_last_fix_s)
        if self.start(since_last_fix_s) is GnssStart.TRACKING:
            return on_s * self.tracking_current_ma
        return on_s * self.acquisition_current_ma


@dataclass(frozen=True, slots=True)
class LoraRadio:
    """A Semtech SX1276 (the badge's LoRa transceiver) in LoRaWAN class A; datasheet figures.

    An uplink costs its time on air at ``tx_current_ma`` plus the two receive windows class A
    opens after it; with no downlink a window closes after ``rx_window_symbols`` symbols (the
    preamble the radio looks for), at the uplink's data rate (EU868/AU915 RX1 offset 0).
    """

    tx_current_ma: float = 29.0  # RFO_HF, +13 dBm (SX1276 datasheet 2.5.1, IDDT)
    rx_current_ma: float = 11.5  # LnaBoost on, band 1 (IDDR_L)
    rx_window_symbols: int = 6
    preamble_symbols: int = 8
    coding_rate: int = 1  # CR 4/(4 + coding_rate): 1 = 4/5
    explicit_header: bool = True
    crc: bool = True

    def symbol_s(self, spreading_factor: int, bandwidth_hz: float) -> float:
        """T_sym = 2^SF / BW (SX1276 datasheet 4.1.1.6)."""
        return float(2**spreading_factor) / bandwidth_hz

    def airtime_s(self, phy_payload_bytes: int, spreading_factor: int, bandwidth_hz: float = 125e3) -> float:
        """Time on air of one LoRa frame (SX1276 datasheet 4.1.1.7, Semtech AN1200.13)::

            T_preamble = (n_preamble + 4.25) T_sym
            n_payload  = 8 + max(ceil((8 PL - 4 SF + 28 + 16 CRC - 20 IH) / (4 (SF - 2 DE))) (CR + 4), 0)

        IH = 1 for an implicit header (LoRaWAN uses explicit: 0); DE = 1 (low data rate
        optimisation) when T_sym >= 16 ms, i.e. SF11 and SF12 at 125 kHz.
        """
        if not 6 <= spreading_factor <= 12:
            raise ValueError("spreading factor must be 6..12")
        if phy_payload_bytes < 0:
            raise ValueError("payload length must not be negative")
        t_sym = self.symbol_s(spreading_factor, bandwidth_hz)
        de = 1 if t_sym >= 16e-3 else 0
        ih = 0 if self.explicit_header else 1
        numerator = 8 * phy_payload_bytes - 4 * spreading_factor + 28 + 16 * int(self.crc) - 20 * ih
        n_payload = 8 + max(math.ceil(numerator / (4 * (spreading_factor - 2 * de))) * (self.coding_rate + 4), 0)
        return (self.preamble_symbols + 4.25) * t_sym + n_payload * t_sym

    def uplink_charge_mA_s(self, app_payload_bytes: int, spreading_factor: int, bandwidth_hz: float = 125e3) -> float:
        """One confirmed-free class A uplink: transmission and two empty receive windows."""
        airtime = self.airtime_s(app_payload_bytes + LORAWAN_OVERHEAD_BYTES, spreading_factor, bandwidth_hz)
        rx_s = 2 * self.rx_window_symbols * self.symbol_s(spreading_factor, bandwidth_hz)
        return airtime * self.tx_current_ma + rx_s * self.rx_current_ma


@dataclass(frozen=True, slots=True)
class BadgeEnergyModel:
    """The whole badge: GNSS, LoRa, the always-on IMU and the sleeping rest, and its battery.

    ``battery_mah`` is a facility setting (the badge's cell); ``usable_fraction`` is what the
    firmware draws before its brown-out cut-off, with some ageing margin.
    """

    gnss: GnssReceiver = GnssReceiver()
    radio: LoraRadio = LoraRadio()
    imu_current_ma: float = 0.55  # accelerometer + gyro, high-performance mode (LSM6DSO class)
    sleep_current_ua: float = 10.0  # MCU in stop mode with RTC, radio sleep, regulator quiescent
    battery_mah: float = 1000.0
    usable_fraction: float = 0.8

    @property
    def baseline_current_ma(self) -> float:
        """What the badge draws with nothing to do: IMU on, everything else asleep."""
        return self.imu_current_ma + (self.sleep_current_ua + self.gnss.backup_current_ua) / 1000.0

    def days(self, mean_current_ma: float) -> float:
        """Battery life in days at a mean current."""
        if mean_current_ma <= 0.0:
            raise ValueError("mean current must be positive")
        return self.battery_mah * self.usable_fraction / mean_current_ma / 24.0


@dataclass(frozen=True, slots=True)
class UplinkEvent:
    app_payload_bytes: int
    spreading_factor: int
    bandwidth_hz: float = 125e3


@dataclass(frozen=True, slots=True)
class Usage:
    """A badge's activity over ``duration_s``: its fixes (seconds since the previous fix each,
    None for a first fix) and its uplinks."""

    duration_s: float
    fix_intervals_s: tuple[float | None, ...]
    uplinks: tuple[UplinkEvent, ...]

    def fixes_per_h(self) -> float:
        return len(self.fix_intervals_s) * SECONDS_PER_HOUR / self.duration_s

    def uplinks_per_h(self) -> float:
        return len(self.uplinks) * SECONDS_PER_HOUR / self.duration_s

    def airtime_s_per_h(self, radio: LoraRadio) -> float:
        airtime = sum(radio.airtime_s(u.app_payload_bytes + LORAWAN_OVERHEAD_BYTES, u.spreading_factor, u.bandwidth_hz)
                      for u in self.uplinks)
        return airtime * SECONDS_PER_HOUR / self.duration_s


def integrated_charge_mA_s(model: BadgeEnergyModel, usage: Usage) -> float:
    """Charge drawn over the usage, event by event: every fix by its own start, every uplink by
    its own payload and data rate, and the baseline over the whole duration."""
    fixes = sum(model.gnss.fix_charge_mA_s(interval) for interval in usage.fix_intervals_s)
    uplinks = sum(model.radio.uplink_charge_mA_s(u.app_payload_bytes, u.spreading_factor, u.bandwidth_hz)
                  for u in usage.uplinks)
    return fixes + uplinks + model.baseline_current_ma * usage.duration_s


def integrated_days(model: BadgeEnergyModel, usage: Usage) -> float:
    """Battery days if the badge kept doing what it did in ``usage``, integrated event by event."""
    return model.days(integrated_charge_mA_s(model, usage) / usage.duration_s)


@dataclass(frozen=True, slots=True)
class Rates:
    """A policy's steady state as a badge API reports it: fixes/h at a typical interval,
    uplinks/h of a typical payload at one data rate."""

    fixes_per_h: float
    uplinks_per_h: float
    mean_app_payload_bytes: float
    spreading_factor: int
    bandwidth_hz: float = 125e3

    @classmethod
    def of(cls, usage: Usage, spreading_factor: int) -> Rates:
        payload = (sum(u.app_payload_bytes for u in usage.uplinks) / len(usage.uplinks)) if usage.uplinks else 0.0
        return cls(usage.fixes_per_h(), usage.uplinks_per_h(), payload, spreading_factor)


def estimated_days(model: BadgeEnergyModel, rates: Rates) -> float:
    """Battery days from steady rates alone: every fix a duty-cycled one at the mean interval
    3600 / fixes_per_h, every uplink of the mean payload. What the badge API can say from a
    policy's figures without a badge's event log (checked against :func:`integrated_days`)."""
    mean_interval_s = SECONDS_PER_HOUR / rates.fixes_per_h if rates.fixes_per_h > 0.0 else None
    per_fix = model.gnss.fix_charge_mA_s(mean_interval_s) if mean_interval_s is not None else 0.0
    per_uplink = model.radio.uplink_charge_mA_s(round(rates.mean_app_payload_bytes), rates.spreading_factor,
                                                rates.bandwidth_hz)
    per_hour = rates.fixes_per_h * per_fix + rates.uplinks_per_h * per_uplink
    return model.days(model.baseline_current_ma + per_hour / SECONDS_PER_HOUR)


def usage_of(
    duration_s: float, fix_times_s: Iterable[float], uplinks: Iterable[UplinkEvent],
    previous_fix_s: float | None = None,
) -> Usage:
    """A :class:`Usage` from fix times (sorted seconds) and uplinks."""
    intervals: list[float | None] = []
    last = previous_fix_s
    for t in fix_times_s:
        intervals.append(None if last is None else t - last)
        last = t
    return Usage(duration_s, tuple(intervals), tuple(uplinks))
