"""``badgetrack demo`` as a user runs it: a subprocess that serves badges, then stops on Ctrl-C."""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path

import httpx

from tests.e2e.demo_run import running_demo

REPO = Path(__file__).resolve().parents[2]


def test_demo_serves_a_walking_fleet_and_stops_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    # A fresh SQLite file (the demo migrates it), no BADGETRACK_ variable of this environment.
    with running_demo(tmp_path, badges=3, speed=120.0, duration_s=900.0) as demo:
        run, banner, port = demo.run, demo.banner, int(demo.base_url.rsplit(":", 1)[1])
        token_match = re.search(r"token\s+(\S+)", banner)
        assert token_match, banner + run.stderr
        assert f"http://127.0.0.1:{port}/api/v1" in banner and f"http://127.0.0.1:{port}/docs" in banner
        assert "curl" in banner
        live_map = re.search(r"Live map\s+(\S+)", banner)
        assert live_map and live_map.group(1) == f"http://127.0.0.1:{port}/dashboard/#token={token_match.group(1)}"
        page = httpx.get(live_map.group(1), timeout=10)  # the fragment stays in the browser
        assert page.status_code == 200 and "dashboard.js" in page.text
        headers = {"Authorization": f"Bearer {token_match.group(1)}"}
        base = f"http://127.0.0.1:{port}/api/v1"

        deadline = time.monotonic() + 40.0
        badges: list[dict] = []
        while time.monotonic() < deadline:
            badges = httpx.get(f"{base}/badges", headers=headers, timeout=10).json()
            if len(badges) == 3 and all(badge["position"] for badge in badges):
                break
            time.sleep(0.25)
        assert len(badges) == 3 and all(badge["position"] for badge in badges), badges
        track = httpx.get(f"{base}/badges/{badges[0]['dev_eui']}/track", headers=headers, timeout=10)
        assert track.status_code == 200 and len(track.json()["features"]) > 10
        # The demo facility's zones exist (and its site plan), and the walking fleet crosses them
        # (badges 0-2 leave the permitted perimeter and enter the restricted tank farm within the
        # 15 minutes).
        fences = httpx.get(f"{base}/geofences", headers=headers, timeout=10).json()
        assert sorted(fence["kind"] for fence in fences) == ["muster", "permitted", "restricted"]
        facility = httpx.get(f"{base}/facilities", headers=headers, timeout=10).json()[0]["id"]
        plan = httpx.get(f"{base}/facilities/{facility}/site-plan", headers=headers, timeout=10)
        assert plan.status_code == 200 and plan.content.startswith(b"\x89PNG")
        kinds: set[str] = set()
        while time.monotonic() < deadline + 30.0 and not {"restricted", "permitted"} <= kinds:
            items = httpx.get(f"{base}/alerts", params={"limit": 1000}, headers=headers, timeout=10).json()["items"]
            kinds = {a["details"]["kind"] for a in items if a["type"].startswith("geofence") and a["details"]["alarm"]}
            time.sleep(0.25)
        assert {"restricted", "permitted"} <= kinds, kinds
        assert httpx.get(f"{base}/badges", timeout=10).status_code == 401

        run.process.send_signal(signal.SIGINT)
        run.process.wait(timeout=20)
    assert run.process.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr
    # The backend's downlinks reached the simulated badges through the demo's stand-in for the
    # network server: the wearers were alerted (the zones above), GNSS fixes were requested.
    assert 'msg="demo wearer alerted"' in run.stderr, run.stderr[-3000:]
    assert re.search(r'msg="downlink sent".*why=gnss_on_demand', run.stderr), run.stderr[-3000:]
    assert (tmp_path / "demo.db").exists()
