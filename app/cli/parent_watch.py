"""A ``serve --workers N`` worker ends when its parent does, however the parent died.

uvicorn's supervisor stops its workers when it is stopped by a signal it can catch; a parent
killed with SIGKILL (or by the OOM killer) leaves them serving on the inherited socket, and the
next ``badgetrack serve`` fails with "address already in use". On Linux the kernel sends the
worker SIGTERM when its parent exits (``prctl(PR_SET_PDEATHSIG)``, prctl(2)), which uvicorn
handles as a graceful shutdown; elsewhere a daemon thread waits on the parent's process sentinel
(multiprocessing's handle that becomes ready when the parent is gone) and does the same.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
from multiprocessing.connection import wait

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _terminate_self() -> None:
    os.kill(os.getpid(), signal.SIGTERM)


def _set_parent_death_signal() -> bool:
    """True when the kernel will signal this process at its parent's exit (Linux only)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _watch_sentinel(sentinel: int) -> None:
    wait([sentinel])
    log.warning("serve parent exited; stopping this worker", extra={"pid": os.getpid()})
    _terminate_self()


def exit_with_parent() -> None:
    """Arrange for this multiprocessing child to receive SIGTERM once its parent has exited.

    Does nothing in a process multiprocessing did not start (``serve`` with one worker). A parent
    that died before the arrangement was made is noticed at once.
    """
    parent = multiprocessing.parent_process()
    if parent is None or parent.pid is None:
        return
    if not _set_parent_death_signal():
        threading.Thread(target=_watch_sentinel, args=(parent.sentinel,), name="parent-watch", daemon=True).start()
    if os.getppid() != parent.pid:
        _terminate_self()
