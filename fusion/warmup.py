"""Load (or compile) every numba kernel the service calls, before the first uplink needs one.

numba compiles a kernel on its first call in a process, or loads it from its on-disk cache
(``cache=True``; ``NUMBA_CACHE_DIR``). With a cold cache (a fresh container, a new release) the
ingest path's kernels take about 20 s to compile; left to the first uplink, that happens inside
its group-commit transaction, holding its badges' row locks while every request behind it waits.
A warm cache still costs a few hundred milliseconds of loading per process. ``warm_up`` pays
either once, at start-up, on a two-uplink walk that takes every compiled path the service takes:
the real-time step (``run_one``) from a restored checkpoint, the filter's summary, the history
replay (``run``), the smoother with its hindsight outlier pass (track reads) and the geodetic
conversion of points. ``tests/api/test_kernel_warmup.py`` checks that a server compiles nothing
after its start-up.
"""

from __future__ import annotations

import time

from fusion.config import FilterConfig
from fusion.ekf import BadgeFilter
from fusion.geodesy import LocalFrame
from fusion.smoother import smooth
from fusion.uplink import Fix, Segment, Uplink

# A walk of no place in particular: 40 steps with a turn and a fix, then 40 more and a pause.
# Loading every kernel from a warm cache takes about 0.5 s; compiling them, 20-40 s (2 cores).
COLD_KERNELS_S = 5.0

_FRAME = LocalFrame(51.0, 4.0, 0.0)
_T0_S = 1_767_225_600  # 2026-01-01
_WALK = (
    Uplink(t0=_T0_S, segments=(Segment(20, 10.0, 3.0, 5.0), Segment(20, 10.0, 3.0, -20.0)),
           fix=Fix(offset_s=20.0, lat=51.0001, lon=4.0001, alt_m=10, hacc_m=4.0, course_deg=90.0, cacc_deg=10)),
    Uplink(t0=_T0_S + 30, segments=(Segment(40, 20.0, 3.2, 2.0), Segment(0, 10.0, 0.0, 0.3))),
)


def warm_up(config: FilterConfig | None = None) -> float:
    """Run every kernel once; the seconds it took (a cold numba cache: tens of seconds)."""
    started_s = time.perf_counter()
    live = BadgeFilter(config)
    live.process(_WALK[0], _FRAME)
    restored = BadgeFilter.from_bytes(live.to_bytes(), config)
    restored.process(_WALK[1], _FRAME)
    restored.summary()
    BadgeFilter(config).process_many(_WALK, _FRAME)
    smooth(None, _WALK, _FRAME, config).geodetic(_FRAME)
    return time.perf_counter() - started_s
