"""The server loads every compiled filter kernel at start-up, not in its first uplink's transaction.

With numba's cache cold (a fresh container, a new release) the kernels take 20-40 s to compile;
left to the first uplink, that happened inside its group-commit transaction, holding its badges'
row locks while every request behind it waited (bench/RESULTS.md, the soak's first minute).

The check runs in a fresh interpreter (in this one earlier tests compiled everything already): a
real server started on SQLite, then the ingest paths (in order, a late uplink replayed) and a
smoothed track read over HTTP. No kernel may gain a compiled signature after start-up: a
signature added later is a kernel ``fusion.warmup`` does not reach (or a new argument type).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

_SCRIPT = r'''
import json, sys, time
import httpx
from numba.core.registry import CPUDispatcher
from app.api.app import create_app
from app.db.migrate import upgrade
from tests.api.conftest import ORIGIN_A, OPERATOR_TOKEN, make_settings, simulated_messages
from tests.live_server import live_server

def compiled():
    return {f"{module.__name__}.{name}": len(value.signatures)
            for module in list(sys.modules.values()) if getattr(module, "__name__", "").startswith("fusion")
            for name, value in vars(module).items() if isinstance(value, CPUDispatcher)}

upgrade(sys.argv[1])
app = create_app(make_settings(sys.argv[1]))
with live_server(app) as base_url:
    at_start = compiled()
    dev_eui = "70b3d57ed00ca11d"
    messages = simulated_messages(dev_eui, "warm-up-app", ORIGIN_A, seed=3,
                                  start_time_s=int(time.time()) - 3600, duration_s=900)
    messages[3], messages[4] = messages[4], messages[3]  # the 4th arrives late: a replay
    statuses = [app.state.pipeline.ingest(message).replayed for message in messages]
    track = httpx.get(f"{base_url}/api/v1/badges/{dev_eui}/track", params={"smooth": "true"},
                      headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=60)
    after = compiled()
print(json.dumps({"at_start": at_start, "after": after, "replayed": sum(statuses),
                  "track_status": track.status_code, "points": len(track.json().get("features", []))}))
'''


def test_no_kernel_compiles_after_start_up(tmp_path: Path) -> None:
    database_url = f"sqlite:///{tmp_path / 'warm.db'}"
    run = subprocess.run([sys.executable, "-c", _SCRIPT, database_url], cwd=REPO, capture_output=True,
                         text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["replayed"] >= 1 and result["track_status"] == 200 and result["points"] > 10, result
    assert any(result["at_start"].values()), "no kernel was loaded at start-up"
    late = {name: (result["at_start"].get(name, 0), count) for name, count in result["after"].items()
            if count != result["at_start"].get(name, 0)}
    assert late == {}, f"kernels compiled after start-up (signatures at start, after): {late}"
