"""TrackPoints: the column container the filter, storage and exports share."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.track import TrackPoints
from tests.fusion._ekf_helpers import FRAME


def _points(times: list[float]) -> TrackPoints:
    t = np.asarray(times, dtype=np.float64)
    return TrackPoints(t, t * 2, t * 3, np.zeros_like(t), np.ones_like(t))


def test_length_concat_empty_and_slicing_by_time() -> None:
    a, b = _points([1.0, 2.0, 3.0]), _points([4.0, 5.0])
    joined = TrackPoints.concat([a, TrackPoints.empty(), b])
    assert len(joined) == 5 and len(TrackPoints.empty()) == 0
    assert len(TrackPoints.concat([])) == 0
    np.testing.assert_array_equal(joined.north_m, [2, 4, 6, 8, 10])
    window = joined.between(2.0, 5.0)  # half-open [start, end)
    np.testing.assert_array_equal(window.time_s, [2.0, 3.0, 4.0])
    np.testing.assert_array_equal(joined.between(None, 2.5).time_s, [1.0, 2.0])
    np.testing.assert_array_equal(joined.between(4.5).time_s, [5.0])
    np.testing.assert_array_equal(joined.take(slice(0, 2)).east_m, [3.0, 6.0])


def test_columns_must_be_one_dimensional_and_equal_length() -> None:
    with pytest.raises(ValueError):
        TrackPoints(np.zeros(3), np.zeros(2), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError):
        TrackPoints(np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))
    ints = TrackPoints([1, 2], [0, 0], [0, 0], [0, 0], [1, 1])  # converted to float64
    assert ints.time_s.dtype == np.float64


def test_geodetic_conversion_round_trips() -> None:
    pts = TrackPoints(np.array([0.0, 1.0]), np.array([10.0, -250.0]), np.array([5.0, 40.0]), np.zeros(2), np.ones(2))
    lat, lon = pts.geodetic(FRAME)
    n, e = FRAME.to_ned(lat, lon, FRAME.alt0_m)
    np.testing.assert_allclose(n, pts.north_m, atol=1e-3)
    np.testing.assert_allclose(e, pts.east_m, atol=1e-3)
    np.testing.assert_allclose(pts.heading_deg, [0.0, 0.0])
