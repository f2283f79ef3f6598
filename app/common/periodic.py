"""A background job that runs a function every ``interval_s`` in a daemon thread until stopped.

Shared by the retention purge and the offline checker of ``badgetrack serve``: the first run
comes ``first_delay_s`` after start (not at once, so startup and short test servers are not
slowed), then every ``interval_s``; ``interval_s <= 0`` disables the job. A failed run is
logged and the next interval tries again; ``stop`` wakes the thread and joins it.
"""

from __future__ import annotations

import logging
import threading

from sqlalchemy.exc import SQLAlchemyError

log = logging.getLogger(__name__)


class PeriodicJob:
    name = "periodic"

    def __init__(self, interval_s: float, first_delay_s: float | None = None) -> None:
        self.interval_s = float(interval_s)
        self.first_delay_s = float(first_delay_s if first_delay_s is not None else min(60.0, self.interval_s))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.runs = 0

    def run_once(self) -> None:
        raise NotImplementedError

    def start(self) -> None:
        if self.interval_s <= 0 or self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None

    def _run(self) -> None:
        delay_s = self.first_delay_s
        while not self._stop.wait(delay_s):
            try:
                self.run_once()
            except SQLAlchemyError:
                log.exception("background job failed; retrying at the next interval", extra={"job": self.name})
            self.runs += 1
            delay_s = self.interval_s
