"""Metrics plumbing of the long-running commands: the multi-process directory of
``serve --workers N`` and the metrics port of ``badgetrack mqtt`` (which has no HTTP server of
its own to put ``/metrics`` on)."""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client.multiprocess import mark_process_dead

from app.api.routers.health import metrics_authorised
from app.common import metrics

log = logging.getLogger(__name__)


@contextmanager
def multiprocess_directory() -> Iterator[Path]:
    """``PROMETHEUS_MULTIPROC_DIR`` for worker processes about to be started: the operator's
    (emptied: values of a previous run would be summed in) or a temporary one, removed after.

    Must be entered before the workers import ``prometheus_client``: the value class is chosen at
    import time from the environment.
    """
    configured = os.environ.get(metrics.MULTIPROC_ENV)
    if configured:
        directory = Path(configured)
        directory.mkdir(parents=True, exist_ok=True)
        for stale in directory.glob("*.db"):
            stale.unlink()
        yield directory
        return
    directory = Path(tempfile.mkdtemp(prefix="badgetrack-metrics-"))
    os.environ[metrics.MULTIPROC_ENV] = str(directory)
    try:
        yield directory
    finally:
        os.environ.pop(metrics.MULTIPROC_ENV, None)
        shutil.rmtree(directory, ignore_errors=True)


def forget_process(pid: int) -> None:
    """A ``serve`` worker died: drop its values of the gauges that only count live processes
    (``livesum``, ``livemostrecent``: WebSocket clients, live badges), or a crashed worker's
    WebSocket clients would stay in the sum. Its counters stay: they did happen."""
    if metrics.multiprocess():
        mark_process_dead(pid)  # type: ignore[no-untyped-call]


class _QuietHandler(WSGIRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        log.debug("metrics request", extra={"line": format % args})


def _metrics_wsgi(token: str | None) -> Callable[..., Iterable[bytes]]:
    def application(environ: dict[str, Any], start_response: Callable[..., Any]) -> Iterable[bytes]:
        if environ.get("PATH_INFO") not in ("/metrics", "/"):
            start_response("404 Not Found", [("Content-Type", "text/plain")])
            return [b"not found\n"]
        if not metrics_authorised(token, environ.get("HTTP_AUTHORIZATION")):
            start_response("401 Unauthorized", [("Content-Type", "text/plain"), ("WWW-Authenticate", "Bearer")])
            return [b"metrics need the bearer token of BADGETRACK_METRICS_TOKEN\n"]
        start_response("200 OK", [("Content-Type", metrics.CONTENT_TYPE)])
        return [metrics.render()]

    return application


@contextmanager
def metrics_server(host: str, port: int, token: str | None) -> Iterator[WSGIServer]:
    """``GET /metrics`` on ``host:port`` in a daemon thread until the block ends."""
    server = make_server(host, port, _metrics_wsgi(token), handler_class=_QuietHandler)
    thread = threading.Thread(target=server.serve_forever, name="metrics", daemon=True)
    thread.start()
    log.info("metrics listening", extra={"host": host, "port": server.server_port})
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()
