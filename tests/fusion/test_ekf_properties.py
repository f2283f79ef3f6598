"""Property tests: any protocol-valid uplink sequence keeps the filter sane (no crash, finite,
monotone time, heading in range, symmetric positive-definite covariance, checkpoint exact)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusion.ekf import BadgeFilter, process_batch
from fusion.uplink import Fix, Segment, Uplink
from tests.fusion._ekf_helpers import FRAME

T0 = 1_760_000_000

segments = st.builds(
    lambda steps, ticks, amp, dh: Segment(steps, ticks / 10, 0.0 if steps == 0 else amp / 100, dh / 100),
    st.integers(0, 255),
    st.integers(1, 65535),
    st.integers(0, 65535),
    st.integers(-32768, 32767),
)
fixes = st.builds(
    lambda offset, dn, de, hacc, course, cacc: Fix(
        offset / 10,
        *FRAME.to_geodetic(dn, de),
        0,
        hacc / 100,
        None if course is None else course / 100,
        cacc,
    ),
    st.integers(0, 65535),
    st.floats(-3000, 3000),
    st.floats(-3000, 3000),
    st.integers(0, 65535),
    st.none() | st.integers(0, 35999),
    st.none() | st.integers(0, 254),
)
uplink_specs = st.lists(
    st.tuples(st.integers(-30, 4000), st.lists(segments, max_size=6), st.none() | fixes),
    min_size=1,
    max_size=12,
)


def _uplinks(specs: list) -> list[Uplink]:
    t = T0
    out = []
    for dt, segs, fix in specs:
        t = max(t + dt, 0)
        up = Uplink(t0=t, segments=tuple(segs), fix=fix)
        out.append(up)
        t = int(up.end_s)
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(uplink_specs)
def test_any_valid_uplink_sequence_keeps_the_filter_sane(specs: list) -> None:
    uplinks = _uplinks(specs)
    flt = BadgeFilter()
    last_time = -math.inf
    for uplink in uplinks:
        out = flt.process(uplink, FRAME)
        p = out.points
        for column in (p.time_s, p.north_m, p.east_m, p.heading_rad, p.accuracy_m):
            assert np.all(np.isfinite(column))
        assert np.all(np.diff(p.time_s) >= 0) and (len(p) == 0 or p.time_s[0] >= last_time)
        if len(p):
            last_time = p.time_s[-1]
        assert np.all((p.heading_rad >= 0) & (p.heading_rad < 2 * math.pi))
        assert np.all(p.accuracy_m >= 0)
    cov = flt.P
    assert np.array_equal(cov, cov.T)
    if flt.initialised:
        assert np.all(np.linalg.eigvalsh(cov) > 0)
    restored = BadgeFilter.from_bytes(flt.to_bytes())
    assert restored.to_bytes() == flt.to_bytes()
    # the batch path agrees with the uplink-by-uplink path, bit for bit
    batch_filter = BadgeFilter()
    process_batch([batch_filter], [uplinks], FRAME)
    assert batch_filter.to_bytes() == flt.to_bytes()
