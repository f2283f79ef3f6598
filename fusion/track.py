"""``TrackPoints``: the fused track of one badge as parallel numpy arrays.

One entry per track point (per step, per standing segment, per applied fix). Columns rather than
objects because a 24 h track holds ~170,000 points and every consumer (storage chunks, exports,
the smoother) works column-wise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

from fusion.geodesy import LocalFrame

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TrackPoints:
    """Equal-length float64 arrays.

    ``time_s``: badge time, Unix seconds (non-decreasing within one filter's output);
    ``north_m``/``east_m``: position in the facility's local NED frame; ``heading_rad``: azimuth
    in [0, 2pi), clockwise from north; ``accuracy_m``: radius of the circle centred on the estimate
    that holds the true position with 95 % probability under the filter's 2x2 position covariance.
    """

    time_s: FloatArray
    north_m: FloatArray
    east_m: FloatArray
    heading_rad: FloatArray
    accuracy_m: FloatArray

    def __post_init__(self) -> None:
        length = None
        for field in fields(self):
            array = np.ascontiguousarray(getattr(self, field.name), dtype=np.float64)
            if array.ndim != 1:
                raise ValueError(f"TrackPoints.{field.name} must be one-dimensional")
            if length is None:
                length = array.shape[0]
            elif array.shape[0] != length:
                raise ValueError("TrackPoints columns must have equal lengths")
            object.__setattr__(self, field.name, array)

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @classmethod
    def trusted(
        cls,
        time_s: FloatArray,
        north_m: FloatArray,
        east_m: FloatArray,
        heading_rad: FloatArray,
        accuracy_m: FloatArray,
    ) -> TrackPoints:
        """Build from arrays already known to be 1-D float64 of equal length (filter output):
        skips the validation copy of ``__init__``, which dominates for short per-uplink tracks."""
        self = object.__new__(cls)
        for name, value in (
            ("time_s", time_s),
            ("north_m", north_m),
            ("east_m", east_m),
            ("heading_rad", heading_rad),
            ("accuracy_m", accuracy_m),
        ):
            object.__setattr__(self, name, value)
        return self

    @classmethod
    def empty(cls) -> TrackPoints:
        return cls(*(np.empty(0, dtype=np.float64) for _ in range(5)))

    @classmethod
    def concat(cls, parts: Sequence[TrackPoints]) -> TrackPoints:
        """Concatenate in the given order (callers pass them in time order)."""
        if not parts:
            return cls.empty()
        return cls(
            *(
                np.concatenate([getattr(part, field.name) for part in parts])
                for field in fields(cls)
            )
        )

    def take(self, index: slice | npt.NDArray[np.intp] | npt.NDArray[np.bool_]) -> TrackPoints:
        """Rows selected by a slice, index array or boolean mask."""
        return TrackPoints(*(getattr(self, field.name)[index] for field in fields(self)))

    def between(self, start_s: float | None = None, end_s: float | None = None) -> TrackPoints:
        """Points with ``start_s <= time_s < end_s`` (either bound may be None = open)."""
        mask = np.ones(len(self), dtype=bool)
        if start_s is not None:
            mask &= self.time_s >= start_s
        if end_s is not None:
            mask &= self.time_s < end_s
        return self.take(mask)

    def geodetic(self, frame: LocalFrame) -> tuple[FloatArray, FloatArray]:
        """Latitude and longitude (degrees) of every point."""
        lat_deg, lon_deg = frame.to_geodetic(self.north_m, self.east_m)
        return np.atleast_1d(lat_deg), np.atleast_1d(lon_deg)

    @property
    def heading_deg(self) -> FloatArray:
        return np.degrees(self.heading_rad)
