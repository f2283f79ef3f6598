"""``badgetrack demo``: the real server plus a simulated fleet posting real webhooks to it.

Nothing is short-circuited: the badges' uplinks are encoded with the protocol codec, wrapped in
The Things Stack v3 webhook bodies and POSTed over loopback HTTP with the ingest token, exactly
as a network server would; the fleet is paced by badge time (an uplink is posted once the wall
clock, scaled by ``--speed``, has passed the end of its last segment). What the demo shows is
therefore what a deployment does.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import secrets
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, TextIO

import httpx

from app.cli.site_plan import MUSTER_M, PERIMETER_M, TANK_FARM_M, corners, site_plan_png
from app.settings import Settings

if TYPE_CHECKING:
    from fusion.geodesy import LocalFrame
    from fusion.simulator import GnssAttempts

log = logging.getLogger(__name__)

# The demo facility: the UFSC campus in Florianópolis, where the thesis' walks were recorded.
DEMO_ORIGIN: tuple[float, float] = (-27.6008, -48.5187)
DEMO_APPLICATION_ID = "demo-badges"
_DEMO_DEV_EUI_PREFIX = "70b3d5499a00"


def demo_dev_eui(index: int) -> str:
    return f"{_DEMO_DEV_EUI_PREFIX}{index:04x}"


@dataclass(frozen=True, slots=True)
class DemoOptions:
    host: str = "127.0.0.1"
    port: int = 8000
    badges: int = 8
    duration_s: float = 2 * 3600.0  # badge time each simulated walk lasts
    speed: float = 1.0  # badge seconds per wall-clock second
    seed: int = 0

    def __post_init__(self) -> None:
        if self.badges < 1 or self.speed <= 0 or self.duration_s <= 0:
            raise ValueError("--badges, --speed and --duration must be positive")
        if not 0 <= self.port <= 65535:
            raise ValueError("--port must be 0..65535")
        # The walks start early enough that badge time catches up with the wall clock at their
        # end (see _walk_fleet); the pipeline refuses uplinks whose t0 is over a day behind.
        if self.duration_s - self.duration_s / self.speed > 86400.0:
            raise ValueError("--duration x (1 - 1/--speed) must stay under a day of badge time")


def _fleet(options: DemoOptions, start_time_s: int, origin: tuple[float, float]) -> list[GnssAttempts]:
    """Each badge's walk, with a GNSS attempt in every uplink (kept on the schedule or on request)."""
    from fusion.geodesy import LocalFrame
    from fusion.simulator import fleet_scenario, simulate_gnss_attempts

    frame = LocalFrame(origin[0], origin[1])
    return [
        simulate_gnss_attempts(fleet_scenario(index, options.duration_s), options.seed + index,
                               start_time_s=start_time_s, frame=frame)
        for index in range(options.badges)
    ]


# Where _DemoDownlinks listens: the push policy (app/notify/push_policy.py) follows loopback push
# URLs only where they are allowed, so the demo allows exactly this address.
_DEMO_PUSH_HOST = "127.0.0.1"


def _demo_push_allowed(settings: Settings) -> dict[str, tuple[str, ...]]:
    """The settings that let the server follow the demo's own push URL (and nothing else new)."""
    update = {"webhook_allow_networks": (*settings.webhook_allow_networks, f"{_DEMO_PUSH_HOST}/32")}
    if settings.tts_hosts:
        update["tts_hosts"] = (*settings.tts_hosts, _DEMO_PUSH_HOST)
    return update


class _DemoDownlinks:
    """Stands in for The Things Stack's downlink queue of the demo badges, on loopback: the
    uplinks carry its push URL (``X-Downlink-Push``), so the backend's downlinks (alerts to the
    wearer, GNSS requests, anything sent with the API) reach it, and the simulated badges act on
    them: a GNSS request delivered after a badge's uplink makes it keep its next GNSS attempt, an
    evacuate alert sends its wearer to the muster point (app/cli/demo_evacuation.py)."""

    def __init__(self) -> None:
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        self._lock = threading.Lock()
        self._fix_requested: set[str] = set()
        self._evacuating: set[str] = set()
        self.received = 0
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                status = outer._receive(self.path, self.rfile.read(int(self.headers.get("content-length") or 0)))
                self.send_response(status)
                self.send_header("content-type", "application/json")
                self.end_headers()
                self.wfile.write(b"{}")

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - quiet
                return

        self._server = ThreadingHTTPServer((_DEMO_PUSH_HOST, 0), Handler)
        self._thread = threading.Thread(target=self._server.serve_forever, name="demo-downlinks", daemon=True)
        self._thread.start()

    def push_url(self, dev_eui: str) -> str:
        port = self._server.server_address[1]
        return (f"http://{_DEMO_PUSH_HOST}:{port}/api/v3/as/applications/{DEMO_APPLICATION_ID}/webhooks/demo"
                f"/devices/{dev_eui}/down/push")

    def _receive(self, path: str, body: bytes) -> int:
        from ingest.codec import Alert, AlertCode, FixNow, decode_downlink

        parts = path.split("/")
        if len(parts) < 10 or parts[-1] not in ("push", "replace"):
            return 404
        dev_eui = parts[-3]
        try:
            downlinks = [base64.b64decode(item["frm_payload"]) for item in json.loads(body)["downlinks"]]
        except (ValueError, KeyError, TypeError):
            return 400
        for payload in downlinks:
            for command in decode_downlink(payload):
                with self._lock:
                    self.received += 1
                    if isinstance(command, FixNow):
                        self._fix_requested.add(dev_eui)
                if isinstance(command, Alert):
                    log.info("demo wearer alerted", extra={"dev_eui": dev_eui, "code": int(command.code)})
                    if command.code == AlertCode.EVACUATE:
                        with self._lock:
                            self._evacuating.add(dev_eui)
        return 200

    def take_fix_request(self, dev_eui: str) -> bool:
        """Was a GNSS fix requested since the last call (the badge gets it after this uplink)?"""
        with self._lock:
            if dev_eui in self._fix_requested:
                self._fix_requested.discard(dev_eui)
                return True
            return False

    def take_evacuation(self, dev_eui: str) -> bool:
        """Was the wearer told to evacuate since the last call?"""
        with self._lock:
            if dev_eui in self._evacuating:
                self._evacuating.discard(dev_eui)
                return True
            return False

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()


# The demo facility's zones, in local metres around the origin (the fleet walks a 20 m aisle grid
# within +-150 m, fusion.simulator.fleet_scenario): a restricted tank farm inside, and a
# permitted area that the outermost aisles (+-150 m) leave, so the fleet raises alerts of both;
# and the muster point the wearers walk to when evacuated (the site plan draws all three).
DEMO_GEOFENCES: tuple[tuple[str, str, tuple[float, float], tuple[float, float]], ...] = (
    ("tank farm (restricted)", "restricted", TANK_FARM_M[0], TANK_FARM_M[1]),
    ("site perimeter (permitted)", "permitted", (-PERIMETER_M, PERIMETER_M), (-PERIMETER_M, PERIMETER_M)),
    ("assembly point A (muster)", "muster", MUSTER_M[0], MUSTER_M[1]),
)


def _ensure_demo_geofences(base_url: str, admin_token: str, origin: tuple[float, float]) -> None:
    """Create the demo zones through the API (admin key), unless a zone of that name exists
    (the demo database persists between runs)."""
    from app.alerts.geometry import local_rectangle
    from fusion.geodesy import LocalFrame

    frame = LocalFrame(origin[0], origin[1])
    with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {admin_token}"}, timeout=30.0) as client:
        existing = {fence["name"] for fence in client.get("/api/v1/geofences").json()}
        for name, kind, north, east in DEMO_GEOFENCES:
            if name in existing:
                continue
            response = client.post("/api/v1/geofences", json={
                "name": name, "kind": kind, "geometry": local_rectangle(frame, north, east)})
            if response.status_code != 201:
                log.warning("demo geofence not created", extra={"name": name, "status_code": response.status_code,
                                                                "body": response.text[:200]})
        _ensure_site_plan(client, frame)


def _ensure_site_plan(client: httpx.Client, frame: LocalFrame) -> None:
    """Upload the demo's site plan (drawn by app/cli/site_plan.py) unless the facility has one."""
    facility = client.get("/api/v1/facilities").json()[0]["id"]
    if client.get(f"/api/v1/facilities/{facility}/basemap").json()["site_plan"] is not None:
        return
    response = client.put(f"/api/v1/facilities/{facility}/site-plan", params=corners(frame), content=site_plan_png(),
                          headers={"Content-Type": "image/png"})
    if response.status_code != 200:
        log.warning("demo site plan not uploaded",
                    extra={"status_code": response.status_code, "body": response.text[:200]})


def _bind(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.set_inheritable(True)
    return sock


def _banner(stream: TextIO, base_url: str, token: str, options: DemoOptions, origin: tuple[float, float]) -> None:
    api = f"{base_url}/api/v1"
    lines = [
        "",
        f"badgetrack demo: {options.badges} simulated badges walking around "
        f"{origin[0]:.5f},{origin[1]:.5f} at {options.speed:g}x real time",
        f"  Live map  {base_url}/dashboard/#token={token}   (open this; Evacuate… sends the fleet to the muster point)",
        f"  API       {api}",
        f"  API docs  {base_url}/docs",
        f"  token     {token}   (admin of the demo facility)",
        "",
        "Try:",
        f'  curl -s -H "Authorization: Bearer {token}" {api}/badges',
        f'  curl -s -H "Authorization: Bearer {token}" {api}/badges/{demo_dev_eui(0)}',
        f'  curl -s -H "Authorization: Bearer {token}" "{api}/badges/{demo_dev_eui(0)}/track?format=geojson"',
        f'  curl -s -H "Authorization: Bearer {token}" "{api}/badges/{demo_dev_eui(0)}/track?smooth=true&format=gpx"',
        f'  curl -s -H "Authorization: Bearer {token}" {api}/geofences',
        f'  curl -s -H "Authorization: Bearer {token}" {api}/alerts',
        "",
        "Ctrl-C stops the demo.",
        "",
    ]
    stream.write("\n".join(lines))
    stream.flush()


def run_demo(settings: Settings, options: DemoOptions, *, stdout: TextIO | None = None) -> int:
    """Migrate, serve, walk the fleet until it is done or SIGINT/SIGTERM; returns the exit code."""
    import uvicorn

    from app.api.app import create_app
    from app.db.migrate import upgrade

    out = stdout or sys.stdout
    stop = threading.Event()

    def _request_stop(signum: int, _frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        origin = settings.origin or DEMO_ORIGIN
        admin_token = settings.admin_token or f"demo-admin-{secrets.token_urlsafe(18)}"
        ingest_token = settings.ingest_token or f"demo-ingest-{secrets.token_urlsafe(18)}"
        settings = settings.model_copy(update={
            "origin": origin, "admin_token": admin_token, "ingest_token": ingest_token, **_demo_push_allowed(settings),
        })
        upgrade(settings.database_url)
        try:
            sock = _bind(options.host, options.port)
        except OSError as exc:
            log.error("cannot listen", extra={"host": options.host, "port": options.port, "error": str(exc)})
            out.write(f"badgetrack demo: cannot listen on {options.host}:{options.port}: {exc.strerror}\n")
            return 1
        app = create_app(settings)
        config = uvicorn.Config(app, log_config=None, lifespan="on", access_log=False)
        server = uvicorn.Server(config)
        # Signals are ours (main thread); uvicorn runs in a thread, where it installs none.
        thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="uvicorn", daemon=True)
        thread.start()
        while not server.started:
            if not thread.is_alive():
                out.write("badgetrack demo: the server did not start (see the log above)\n")
                return 1
            if stop.wait(0.05):
                break
        port = sock.getsockname()[1]
        host = f"[{options.host}]" if ":" in options.host else options.host
        base_url = f"http://{host}:{port}"
        try:
            if not stop.is_set():
                _ensure_demo_geofences(base_url, admin_token, origin)
                _banner(out, base_url, admin_token, options, origin)
                _walk_fleet(base_url, ingest_token, options, origin, stop)
                if not stop.is_set():
                    out.write("badgetrack demo: the fleet's walks are over; the server keeps running (Ctrl-C)\n")
                    out.flush()
                    stop.wait()
        finally:
            server.should_exit = True
            thread.join(timeout=15.0)
            sock.close()
        out.write("badgetrack demo: stopped\n")
        out.flush()
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _walk_fleet(
    base_url: str,
    ingest_token: str,
    options: DemoOptions,
    origin: tuple[float, float],
    stop: threading.Event,
) -> None:
    if options.speed <= 0:
        raise ValueError("speed must be positive")
    # Badge time runs ``speed`` times faster than the wall clock; start the walks early enough
    # that they end when the accelerated playback does, so badge time never runs ahead of the
    # wall clock (an API reader asking for "the last hour" sees the points).
    from app.cli.demo_evacuation import SendingSchedule, evacuation_walk
    from ingest.codec import encode_uplink
    from ingest.ttn import ttn_uplink_body

    start_time_s = int(time.time() + options.duration_s / options.speed - options.duration_s)
    schedule = SendingSchedule(_fleet(options, start_time_s, origin))
    fleet = schedule.fleet  # replaced walk by walk as wearers evacuate
    armed = [False] * len(fleet)  # a GNSS request reached the badge: it keeps its next attempt
    downlinks = _DemoDownlinks()
    wall_start = time.monotonic()
    posted = failed = answered = 0
    with contextlib.closing(downlinks), httpx.Client(
        base_url=base_url, headers={"Authorization": f"Bearer {ingest_token}"}, timeout=30.0
    ) as client:
        while (item := schedule.next()) is not None:
            # Badge clock runs ``speed`` times faster than the wall clock from the walk's start.
            wait_s = (item.due_s - start_time_s) / options.speed - (time.monotonic() - wall_start)
            if wait_s > 0 and stop.wait(wait_s):
                break
            if stop.is_set():
                break
            dev_eui = demo_dev_eui(item.badge)
            if downlinks.take_evacuation(dev_eui):  # told before this uplink: off to the muster point
                walk_start_s = fleet[item.badge].walk.uplinks[item.index].t0
                to_muster = evacuation_walk(fleet[item.badge], walk_start_s, options.seed + item.badge)
                schedule.replace(item.badge, to_muster, first_f_cnt=item.f_cnt)
                log.info("demo wearer evacuating", extra={"dev_eui": dev_eui})
                continue
            uplink = fleet[item.badge].kept(item.index, requested=armed[item.badge])
            if armed[item.badge] and fleet[item.badge].walk.uplinks[item.index].fix is not None:
                armed[item.badge] = False
                if uplink.fix_time_s is not None and uplink.fix_time_s >= fleet[item.badge].dense_until_s:
                    answered += 1
                    log.info("demo badge took a GNSS fix on request", extra={"dev_eui": dev_eui})
            delivered = downlinks.take_fix_request(dev_eui)  # in this uplink's receive window
            body = ttn_uplink_body(
                dev_eui=dev_eui, f_cnt=item.f_cnt, payload=encode_uplink(uplink), received_at=datetime.now(UTC),
                application_id=DEMO_APPLICATION_ID,
            )
            headers = {"X-Downlink-Push": downlinks.push_url(dev_eui), "X-Downlink-Apikey": "demo"}
            armed[item.badge] = armed[item.badge] or delivered
            try:
                response = client.post("/api/v1/ingest/ttn", json=body, headers=headers)
            except httpx.HTTPError as exc:
                failed += 1
                log.warning("demo uplink not delivered", extra={"dev_eui": dev_eui, "error": str(exc)})
                continue
            if response.is_success:
                posted += 1
                log.debug("demo uplink", extra={"dev_eui": dev_eui, "status": response.json().get("status")})
            else:
                failed += 1
                log.warning(
                    "demo uplink refused",
                    extra={"dev_eui": dev_eui, "status_code": response.status_code, "body": response.text[:200]},
                )
            if (posted + failed) % 100 == 0:
                log.info("demo fleet", extra={"posted": posted, "failed": failed, "fixes_on_request": answered,
                                              "downlinks": downlinks.received})
    log.info("demo fleet stopped" if stop.is_set() else "demo fleet done",
             extra={"posted": posted, "failed": failed, "fixes_on_request": answered})
