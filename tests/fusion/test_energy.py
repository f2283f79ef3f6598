"""The energy model against hand calculations (SX1276 datasheet 4.1.1.7; MAX-M10S figures)."""

from __future__ import annotations

import math

import pytest

from fusion.energy import (
    LORAWAN_OVERHEAD_BYTES,
    BadgeEnergyModel,
    GnssReceiver,
    GnssStart,
    LoraRadio,
    Rates,
    UplinkEvent,
    estimated_days,
    integrated_days,
    usage_of,
)

# A fix uplink of protocol v1 with one segment: 6 + 7 + 17 = 30 bytes of application payload,
# 43 bytes of PHY payload with the 13 bytes of LoRaWAN framing.
APP_PAYLOAD_BYTES = 30
PHY_PAYLOAD_BYTES = APP_PAYLOAD_BYTES + LORAWAN_OVERHEAD_BYTES


def test_airtime_sf7_125khz_by_hand() -> None:
    # T_sym = 2^7 / 125 kHz = 1.024 ms; preamble (8 + 4.25) * 1.024 = 12.544 ms.
    # Payload: 8*43 - 4*7 + 28 + 16 - 0 = 360; 360 / (4*7) = 12.857 -> 13; 13 * 5 = 65; + 8 = 73
    # symbols = 74.752 ms. Total 87.296 ms.
    assert LoraRadio().airtime_s(PHY_PAYLOAD_BYTES, 7) == pytest.approx(0.087296, abs=1e-9)


def test_airtime_sf12_125khz_by_hand() -> None:
    # T_sym = 2^12 / 125 kHz = 32.768 ms (>= 16 ms: low data rate optimisation, DE = 1).
    # Preamble 12.25 * 32.768 = 401.408 ms. Payload: 8*43 - 48 + 28 + 16 = 340; 340 / (4*10) = 8.5
    # -> 9; 9 * 5 = 45; + 8 = 53 symbols = 1736.704 ms. Total 2138.112 ms.
    assert LoraRadio().airtime_s(PHY_PAYLOAD_BYTES, 12) == pytest.approx(2.138112, abs=1e-9)


def test_low_data_rate_optimisation_only_at_sf11_and_sf12() -> None:
    radio = LoraRadio()
    # SF10: T_sym 8.192 ms, DE = 0: 8*43 - 40 + 44 = 348; / 40 = 8.7 -> 9; 45 + 8 = 53 symbols.
    assert radio.airtime_s(PHY_PAYLOAD_BYTES, 10) == pytest.approx((12.25 + 53) * 8.192e-3, abs=1e-9)
    # SF11: T_sym 16.384 ms, DE = 1: 8*43 - 44 + 44 = 344; / 36 = 9.56 -> 10; 50 + 8 = 58 symbols.
    assert radio.airtime_s(PHY_PAYLOAD_BYTES, 11) == pytest.approx((12.25 + 58) * 16.384e-3, abs=1e-9)


def test_uplink_charge_is_transmission_and_two_empty_receive_windows() -> None:
    radio = LoraRadio()
    # 87.296 ms at 29 mA, and 2 windows of 6 symbols (1.024 ms) at 11.5 mA.
    expected = 0.087296 * 29.0 + 2 * 6 * 1.024e-3 * 11.5
    assert radio.uplink_charge_mA_s(APP_PAYLOAD_BYTES, 7) == pytest.approx(expected, rel=1e-12)


def test_hot_fix_by_hand() -> None:
    gnss = GnssReceiver()
    # 240 s after the previous fix: ephemerides valid (4 h), a hot start: TTFF 1 s + 2.5 s to let
    # hacc settle, at the 12 mA acquisition current: 42 mA s.
    assert gnss.start(240.0) is GnssStart.HOT
    assert gnss.fix_charge_mA_s(240.0) == pytest.approx(42.0, rel=1e-12)


def test_start_by_time_since_the_last_fix() -> None:
    gnss = GnssReceiver()
    assert gnss.start(None) is GnssStart.COLD
    assert gnss.start(1.0) is GnssStart.TRACKING
    assert gnss.fix_charge_mA_s(1.0) == pytest.approx(9.0)  # one second of tracking
    assert gnss.start(5 * 3600.0) is GnssStart.WARM
    assert gnss.fix_charge_mA_s(5 * 3600.0) == pytest.approx((25.0 + 2.5) * 12.0)
    assert gnss.start(30 * 86400.0) is GnssStart.COLD
    assert gnss.fix_charge_mA_s(None) == pytest.approx((29.0 + 2.5) * 12.0)


def test_battery_days_of_the_baseline_alone() -> None:
    model = BadgeEnergyModel()
    # 1000 mAh * 0.8 at 0.55 mA + 10 uA + 35 uA = 0.595 mA: 1344.5 h = 56.02 days.
    assert model.days(model.baseline_current_ma) == pytest.approx(800.0 / 0.595 / 24.0, rel=1e-12)


def test_rate_estimate_matches_the_event_integral_for_a_regular_schedule() -> None:
    model = BadgeEnergyModel()
    hour_s = 3600.0
    fixes = [240.0 * k for k in range(1, 16)]
    uplinks = [UplinkEvent(13, 7)] * 120 + [UplinkEvent(30, 7)] * 15
    usage = usage_of(hour_s, fixes, uplinks, previous_fix_s=0.0)
    integrated = integrated_days(model, usage)
    estimated = estimated_days(model, Rates.of(usage, spreading_factor=7))
    assert math.isclose(estimated, integrated, rel_tol=0.01)
    # GNSS every 240 s costs days: fewer than the baseline alone.
    assert integrated < model.days(model.baseline_current_ma)


def test_invalid_radio_parameters_are_rejected() -> None:
    with pytest.raises(ValueError):
        LoraRadio().airtime_s(20, 13)
    with pytest.raises(ValueError):
        LoraRadio().airtime_s(-1, 7)
