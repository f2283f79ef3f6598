"""The filter checkpoint stored with every uplink: its size and the cost of writing and reading it.

Fleet and shift walks of the simulator (60 min, seeds 0-3, nominal sensors), one ``BadgeFilter``
per walk, ``to_bytes`` after every uplink: bytes per uplink (all, and while the copy of
"Withdrawing an accepted fix" is carried), then ``to_bytes`` / ``from_bytes`` CPU on the last
state without a copy and the last with one (best of 7 x 5000 calls). Usage:

    .venv/bin/python bench/checkpoint.py

Timings are for the quiet lock (``flock /work/quiet.lock``); results: bench/RESULTS.md.
"""

from __future__ import annotations

import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion import _kernel as K  # noqa: E402
from fusion.ekf import BadgeFilter  # noqa: E402
from fusion.geodesy import LocalFrame  # noqa: E402
from fusion.simulator import fleet_scenario, shift_scenario, simulate  # noqa: E402


def main() -> None:
    frame = LocalFrame(-27.6, -48.5)
    sizes: list[int] = []
    carried: list[bool] = []
    states: dict[bool, bytes] = {}
    for name in ("fleet", "shift"):
        for seed in range(4):
            scenario = fleet_scenario(seed, 3600.0) if name == "fleet" else shift_scenario()
            walk = simulate(scenario, seed=seed, start_time_s=1_760_000_000, frame=frame)
            f = BadgeFilter()
            for uplink in walk.uplinks:
                f.process(uplink, frame)
                data = f.to_bytes()
                with_copy = bool(f._fs[0, K.FS_SH_ACTIVE])
                sizes.append(len(data))
                carried.append(with_copy)
                states[with_copy] = data
    s, c = np.array(sizes), np.array(carried)
    print(f"checkpoint version {states[False][0]}: {len(s)} uplinks, {c.mean():.0%} carrying a copy")
    print(f"bytes per uplink: mean {s.mean():.0f}, without a copy {s[~c].min()}, with one mean "
          f"{s[c].mean():.0f} (min {s[c].min()}, max {s[c].max()})")
    for with_copy in (False, True):
        data = states[with_copy]
        f = BadgeFilter.from_bytes(data)
        n = 5000
        write = min(timeit.repeat(f.to_bytes, number=n, repeat=7)) / n * 1e6
        read = min(timeit.repeat(lambda d=data: BadgeFilter.from_bytes(d), number=n, repeat=7)) / n * 1e6
        print(f"{'with' if with_copy else 'without'} a copy ({len(data)} B): to_bytes {write:.1f} us, "
              f"from_bytes {read:.1f} us")


if __name__ == "__main__":
    main()
