"""``serve --workers N``: the parent process that runs the workers and stops them gracefully.

uvicorn's own supervisor (uvicorn/supervisors/multiprocess.py, 0.58) runs a plain
``uvicorn.Server`` in each worker, so none of them drains: ``/readyz`` never turns 503 before the
listener closes. On SIGTERM it sends SIGTERM to every worker and joins them without a time
limit, while it keeps its own copy of the listening socket open: connections the kernel queues
after the workers stopped accepting wait for nobody and are reset when the parent finally exits.

Here each worker runs the server of a single-worker ``serve`` (app/cli/server.py: drain, then
graceful stop, exit 0). On SIGTERM or SIGINT the parent closes its copy of the listening socket
(the workers keep theirs until they stop accepting, so a connection is served or refused, never
left in a queue), forwards SIGTERM to every worker, waits at most ``stop_timeout_s`` for them and
kills the ones still running. A worker that dies on its own is replaced (its live-process gauges
dropped); one that fails to start (uvicorn's exit status 3) stops the whole service, as it would
fail the same way again.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import socket
import time
from collections.abc import Callable
from multiprocessing.connection import wait
from multiprocessing.context import SpawnProcess
from types import FrameType

from uvicorn.config import STARTUP_FAILURE

from app.cli.metrics import forget_process

log = logging.getLogger(__name__)

# What a worker needs beyond its drain and its requests' graceful timeout: the app's lifespan
# shutdown (background jobs, webhook leases) and the interpreter's exit (seconds of garbage
# collection on a loaded machine).
WORKER_EXIT_S = 15.0

_spawn = multiprocessing.get_context("spawn")  # a fresh interpreter: nothing of the parent's state


class Supervisor:
    """``workers`` processes running ``target(sock)``, each serving the listening socket ``sock``
    until SIGTERM/SIGINT. ``target`` is called in a fresh interpreter: a module-level function."""

    def __init__(self, sock: socket.socket, target: Callable[[socket.socket], None], *, workers: int,
                 stop_timeout_s: float) -> None:
        self._sock = sock
        self._target = target
        self._count = workers
        self._stop_timeout_s = stop_timeout_s
        self._workers: list[SpawnProcess] = []
        self._signalled: int | None = None

    def run(self) -> int:
        """The exit status: 0 when every worker stopped cleanly in time, 3 when one could not
        start, 1 otherwise."""
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            self._workers = [self._start() for _ in range(self._count)]
            status = self._supervise()
            stopped = self._stop_all()
            return status or stopped
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _on_signal(self, sig: int, frame: FrameType | None) -> None:
        self._signalled = sig

    def _start(self) -> SpawnProcess:
        worker = _spawn.Process(target=self._target, args=(self._sock,), name="badgetrack-serve-worker")
        worker.start()
        return worker

    def _supervise(self) -> int:
        """Replace dead workers until a signal arrives (0) or one fails to start (STARTUP_FAILURE)."""
        while self._signalled is None:
            wait([worker.sentinel for worker in self._workers], timeout=0.2)
            for index, worker in enumerate(self._workers):
                if worker.exitcode is None or self._signalled is not None:
                    continue
                if worker.exitcode == STARTUP_FAILURE:
                    log.error("worker failed to start; stopping", extra={"pid": worker.pid})
                    return STARTUP_FAILURE
                log.warning("worker died; starting another", extra={"pid": worker.pid, "exitcode": worker.exitcode})
                if worker.pid is not None:
                    forget_process(worker.pid)
                self._workers[index] = self._start()
        log.info("stopping workers", extra={"signal": signal.Signals(self._signalled).name,
                                            "timeout_s": self._stop_timeout_s})
        return 0

    def _stop_all(self) -> int:
        self._sock.close()
        for worker in self._workers:
            if worker.exitcode is None and worker.pid is not None:
                os.kill(worker.pid, signal.SIGTERM)
        deadline = time.monotonic() + self._stop_timeout_s
        for worker in self._workers:
            worker.join(max(0.0, deadline - time.monotonic()))
        status = 0
        for worker in self._workers:
            if worker.exitcode is None:
                log.error("worker did not stop in time; killed", extra={"pid": worker.pid})
                worker.kill()
                worker.join()
                status = 1
            elif worker.exitcode != 0 and self._signalled is not None:
                log.error("worker stopped with an error", extra={"pid": worker.pid, "exitcode": worker.exitcode})
                status = 1
        log.info("workers stopped", extra={"status": status})
        return status
