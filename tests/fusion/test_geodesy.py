"""Local NED frame: round trips and agreement with pymap3d."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from fusion.geodesy import LocalFrame

FRAME = LocalFrame(-27.6003, -48.5184, 12.0)


def test_round_trip_arrays_within_a_millimetre() -> None:
    rng = np.random.default_rng(0)
    north = rng.uniform(-2000, 2000, 500)
    east = rng.uniform(-2000, 2000, 500)
    lat, lon = FRAME.to_geodetic(north, east)
    back_n, back_e = FRAME.to_ned(lat, lon, FRAME.alt0_m)
    # to_geodetic places points on the tangent plane; back at the origin's height the difference
    # is the plane's curvature drop acting on the horizontal axes: far below a millimetre here.
    assert np.max(np.abs(back_n - north)) < 1e-3
    assert np.max(np.abs(back_e - east)) < 1e-3


def test_scalars_stay_scalars_and_match_pymap3d() -> None:
    n, e = FRAME.to_ned(-27.601, -48.517, 15.0)
    assert isinstance(n, float) and isinstance(e, float)
    ref_n, ref_e, _ = pymap3d.geodetic2ned(-27.601, -48.517, 15.0, -27.6003, -48.5184, 12.0)
    assert n == pytest.approx(ref_n, abs=1e-9) and e == pytest.approx(ref_e, abs=1e-9)
    # 0.0007 deg of latitude south is about 77.5 m south; east grows with longitude.
    assert n == pytest.approx(-77.5, abs=0.5)
    assert e > 0


def test_origin_maps_to_zero() -> None:
    n, e = FRAME.to_ned(FRAME.lat0_deg, FRAME.lon0_deg, FRAME.alt0_m)
    assert abs(n) < 1e-9 and abs(e) < 1e-9
    lat, lon = FRAME.to_geodetic(0.0, 0.0)
    assert lat == pytest.approx(FRAME.lat0_deg, abs=1e-12)
    assert lon == pytest.approx(FRAME.lon0_deg, abs=1e-12)


@pytest.mark.parametrize("lat, lon", [(91.0, 0.0), (-90.5, 0.0), (0.0, 180.5)])
def test_origin_out_of_range_is_rejected(lat: float, lon: float) -> None:
    with pytest.raises(ValueError):
        LocalFrame(lat, lon)


def test_scalar_fix_conversion_matches_pymap3d() -> None:
    rng = np.random.default_rng(3)
    for frame in (FRAME, LocalFrame(64.1, -21.9, 50.0), LocalFrame(0.0, 179.99)):
        for _ in range(200):
            lat = frame.lat0_deg + rng.uniform(-0.02, 0.02)
            lon = min(max(frame.lon0_deg + rng.uniform(-0.02, 0.02), -180.0), 180.0)
            alt = rng.uniform(-50, 100)
            n, e = frame.ned_of_fix(lat, lon, alt)
            ref_n, ref_e, _ = pymap3d.geodetic2ned(lat, lon, alt, frame.lat0_deg, frame.lon0_deg, frame.alt0_m)
            assert abs(n - ref_n) < 1e-6 and abs(e - ref_e) < 1e-6


@pytest.mark.parametrize("frame", [FRAME, LocalFrame(64.1, -21.9, 50.0), LocalFrame(0.0, 179.99),
                                   LocalFrame(89.99, 10.0), LocalFrame(-45.0, -180.0, -30.0)])
def test_compiled_to_geodetic_matches_pymap3d(frame: LocalFrame) -> None:
    """The compiled conversion is pymap3d's ``ned2geodetic`` (down = 0), to far below a millimetre
    (1e-9 degrees of latitude is 0.1 mm), across hemispheres, the antimeridian and near a pole."""
    rng = np.random.default_rng(11)
    north = rng.uniform(-3000, 3000, 400)
    east = rng.uniform(-3000, 3000, 400)
    lat, lon = frame.to_geodetic(north, east)
    ref_lat, ref_lon, _ = pymap3d.ned2geodetic(north, east, np.zeros_like(north), frame.lat0_deg,
                                               frame.lon0_deg, frame.alt0_m)
    assert np.max(np.abs(lat - ref_lat)) < 1e-9
    assert np.max(np.abs(((lon - ref_lon) + 180.0) % 360.0 - 180.0)) < 1e-9
    grid_lat, grid_lon = frame.to_geodetic(north.reshape(20, 20), east.reshape(20, 20))
    assert grid_lat.shape == (20, 20) and np.array_equal(grid_lat.reshape(-1), lat)
    assert np.array_equal(grid_lon.reshape(-1), lon)
    one_lat, one_lon = frame.to_geodetic(float(north[7]), float(east[7]))
    assert isinstance(one_lat, float) and (one_lat, one_lon) == (lat[7], lon[7])


def test_to_geodetic_refuses_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="shape"):
        FRAME.to_geodetic(np.zeros(3), np.zeros(4))
