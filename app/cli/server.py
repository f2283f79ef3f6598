"""The HTTP server of ``badgetrack serve``, one process of it: uvicorn with our graceful stop.

The same code runs a single-worker ``serve`` and each worker of ``serve --workers N``
(app/cli/supervisor.py), so both stop the same way: the first SIGTERM/SIGINT makes ``/readyz``
answer 503 for ``BADGETRACK_SHUTDOWN_DRAIN_S`` while requests are still served, then the listener
closes, requests in flight get ``GRACEFUL_SHUTDOWN_S`` to finish, the app's lifespan ends (the
background jobs stop, the webhook worker releases its leases) and the process exits 0.
"""

from __future__ import annotations

import logging
import signal
import socket
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

import uvicorn

log = logging.getLogger(__name__)

# SIGTERM: the listener closes at once, requests in flight get this long to finish (each ingest is
# committed or not; an ingest webhook answers within its deadline), then the background jobs stop.
GRACEFUL_SHUTDOWN_S = 10


def draining(app: Any) -> None:
    readiness = getattr(app.state, "readiness", None)
    if readiness is not None:
        readiness.draining = True


class GracefulServer(uvicorn.Server):
    """uvicorn re-raises SIGINT/SIGTERM after its graceful shutdown, so the process dies by the
    signal; a requested stop that completed cleanly should exit with status 0 instead."""

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self.should_exit and sig == signal.SIGINT:
            self.force_exit = True  # second Ctrl-C: do not wait for open connections
        else:
            self.should_exit = True


class DrainingServer(GracefulServer):
    """The first SIGTERM/SIGINT makes /readyz answer 503 (``on_drain``) and closes the listener
    only ``drain_s`` later, so that the load balancer has taken the process out of rotation.

    A further SIGTERM during the drain changes nothing: a worker of ``serve --workers N`` gets one
    from its supervisor and often one more from whoever stopped the service (systemd signals the
    whole control group, a terminal's Ctrl-C the whole process group). A further SIGINT (Ctrl-C
    again) cuts the drain short.
    """

    def __init__(self, config: uvicorn.Config, *, drain_s: float, on_drain: Callable[[], None]) -> None:
        super().__init__(config)
        self.drain_s = drain_s
        self.on_drain = on_drain
        self._drain_timer: threading.Timer | None = None

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self.drain_s <= 0 or (self._drain_timer is not None and sig == signal.SIGINT):
            super().handle_exit(sig, frame)
            return
        if self._drain_timer is not None:
            return
        log.info("draining before shutdown", extra={"drain_s": self.drain_s})
        self.on_drain()
        self._drain_timer = threading.Timer(self.drain_s, super().handle_exit, args=(sig, frame))
        self._drain_timer.daemon = True
        self._drain_timer.start()


def run_server(app: Any, *, drain_s: float, host: str = "127.0.0.1", port: int = 8000,
               sockets: list[socket.socket] | None = None) -> None:
    """Serve ``app`` on ``host:port`` (or on the listening ``sockets`` a supervisor bound) until
    a signal stops it gracefully."""
    config = uvicorn.Config(app, host=host, port=port, log_config=None, proxy_headers=True,
                            timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S)
    DrainingServer(config, drain_s=drain_s, on_drain=lambda: draining(app)).run(sockets)
