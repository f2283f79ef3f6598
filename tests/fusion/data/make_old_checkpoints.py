"""Write tests/fusion/data/old_checkpoints.json: checkpoints of every version as the code of its
time wrote them, and the state main's ``BadgeFilter.from_bytes`` restored from each (the
reference for tests/fusion/test_checkpoint_versions.py).

Not run by the tests. How the file was made (session 9; each version's own ``fusion`` package
run on the same walk, then the restore on main 597e7a0, before the table-driven ``from_bytes``):

    for v in 1:ee69d62 2:973b1bd 3:cf890ae 4:a0403f5 5:f9fab51 6:0090581 7:597e7a0; do
        mkdir -p /tmp/old/${v%%:*} && git archive ${v#*:} fusion | tar -x -C /tmp/old/${v%%:*}
        PYTHONPATH=/tmp/old/${v%%:*} python tests/fusion/data/make_old_checkpoints.py write ${v%%:*} ${v#*:}
    done
    PYTHONPATH=/tmp/old/7 python tests/fusion/data/make_old_checkpoints.py restore 597e7a0 1 2 3 4 5 6 7

and version 8, by the tree that introduced it (the table-driven ``from_bytes``, branch
fusion-checkpoint), from that tree: ``write 8 <commit>`` then ``restore <commit> 8``; version 9
(the log odds of the learnt R scale) the same from the merge that introduced it (branch
fusion-evidence, bcb1eb1): ``write 9 bcb1eb1`` then ``restore bcb1eb1 9``. A new version: the
same two commands from its tree.

It only uses what every version has: ``Uplink``/``Segment``/``Fix``, ``LocalFrame``,
``BadgeFilter.process`` / ``to_bytes`` / ``from_bytes`` and the kernel's FS_* / IS_* names.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

OUT = Path(__file__).with_name("old_checkpoints.json")
T0 = 1_760_000_000


def _walk() -> list:
    """A 50-minute patrol: 10-s uplinks of 20 steps with a slow turn, fixes every uplink for the
    first 2 minutes and every 240 s after, 35 m of multipath at the second sparse fix, a 3-minute
    stand at 1500 s, one lost uplink (a gap) at 2000 s."""
    import numpy as np

    from fusion.geodesy import LocalFrame
    from fusion.uplink import Fix, Segment, Uplink

    frame = LocalFrame(-27.6, -48.5, 10.0)
    rng = np.random.default_rng(9)
    north = east = 0.0
    psi = 0.3
    length = 0.5 * 3.0**0.25
    uplinks = []
    sparse = 0
    for k in range(300):
        start = 10 * k
        standing = 1500 <= start < 1680
        turn = 0.0 if standing else 4.0 * math.sin(start / 300.0)
        if not standing:
            for _ in range(20):
                psi += math.radians(turn / 20.0)
                north += length * math.cos(psi)
                east += length * math.sin(psi)
        seg = Segment(0, 10.0, 0.0, round(0.3 * 10.0, 2)) if standing else Segment(
            20, 10.0, 3.0, round(turn + 0.3 * 10.0, 2))
        fix = None
        if start < 120 or (start - 120) % 240 == 0:
            fn, fe = north + rng.normal(0, 2.5), east + rng.normal(0, 2.5)
            if start >= 120:
                sparse += 1
                if sparse == 2:
                    fe -= 35.0
            lat, lon = frame.to_geodetic(fn, fe)
            course = None if standing else round(math.degrees(psi) % 360.0 + rng.normal(0, 3.0), 2) % 360.0
            fix = Fix(10.0, lat, lon, 10, 2.5, course, None if standing else 4)
        if start == 2000:
            continue  # lost
        uplinks.append((Uplink(t0=T0 + start, segments=(seg,), fix=fix), frame))
    return uplinks


def write(version: int, commit: str) -> None:
    from fusion.ekf import BadgeFilter

    f = BadgeFilter()
    seen: dict[int, int] = {}
    taken = []
    for n, (uplink, frame) in enumerate(_walk()):
        f.process(uplink, frame)
        data = f.to_bytes()
        assert data[0] == version, (data[0], version)
        # the first checkpoint of each length (with / without a copy), then a few more spread
        # over the walk (after the stand, after the gap, at the end)
        if seen.get(len(data), 0) < 1 or n in (3, 160, 200, 298):
            seen[len(data)] = seen.get(len(data), 0) + 1
            taken.append({"after_uplink": n, "hex": data.hex()})
    doc = json.loads(OUT.read_text()) if OUT.exists() else {"versions": {}}
    doc["versions"][str(version)] = {"commit": commit, "restored_by": None, "checkpoints": taken}
    _dump(doc)


def _dump(doc: dict) -> None:
    """One line per checkpoint (a frozen fixture: diffs stay readable)."""
    lines = ["{", ' "versions": {']
    for n, (version, entry) in enumerate(sorted(doc["versions"].items())):
        lines.append(f'  "{version}": {{"commit": "{entry["commit"]}", "restored_by": "{entry["restored_by"]}", '
                     '"checkpoints": [')
        cps = entry["checkpoints"]
        lines += [f"   {json.dumps(cp, separators=(',', ':'))}{',' if i < len(cps) - 1 else ''}"
                  for i, cp in enumerate(cps)]
        lines.append("  ]}" + ("," if n < len(doc["versions"]) - 1 else ""))
    lines += [" }", "}"]
    OUT.write_text("\n".join(lines) + "\n")


def restore(commit: str, versions: list[str]) -> None:
    """The restore of the given versions' checkpoints by this tree, by field name (lists of
    floats / ints)."""
    import numpy as np

    from fusion import _kernel as K
    from fusion.ekf import BadgeFilter

    fs_names = sorted((n for n in dir(K) if n.startswith("FS_") and isinstance(getattr(K, n), int)),
                      key=lambda n: getattr(K, n))
    is_names = sorted((n for n in dir(K) if n.startswith("IS_")), key=lambda n: getattr(K, n))
    doc = json.loads(OUT.read_text())
    for version in versions:
        entry = doc["versions"][version]
        entry["restored_by"] = commit
        for cp in entry["checkpoints"]:
            f = BadgeFilter.from_bytes(bytes.fromhex(cp["hex"]))
            fs = f._fs[0]
            state: dict[str, object] = {"x": f._x[0].tolist(), "P": f._p[0].reshape(25).tolist()}
            for name in fs_names:
                i = getattr(K, name)
                end = {"FS_STYLE_BANK": K.FS_STYLE_BANK + K.STYLE_SLOTS * K.STYLE_SLOT_SIZE,
                       "FS_SH_X": i + 5, "FS_SH_P": i + 25, "FS_SH_FS": i + K.N_FS_FILTER,
                       "FS_SH_IS": i + K.N_IS}.get(name, i + 1)
                state[name] = fs[i:end].tolist()
            for name in is_names:
                state[name] = int(f._is[0, getattr(K, name)])
            assert np.all(np.isfinite(fs))
            cp["restored_by_main"] = state
    _dump(doc)


if __name__ == "__main__":
    if sys.argv[1] == "write":
        write(int(sys.argv[2]), sys.argv[3])
    else:
        restore(sys.argv[2], sys.argv[3:])
