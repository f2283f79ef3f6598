"""Group commit: concurrent ingests gathered for a few milliseconds and stored in one transaction.

Per uplink, one transaction costs a handful of database round trips and a commit (a WAL flush)
whatever it holds; a batch of N uplinks pays them once (``Pipeline.ingest_batch``). Callers (the
webhook routes, the MQTT workers) hand their message to ``GroupCommit`` and get its outcome back
only after the commit that holds it, so "2xx / ack only after commit" is unchanged.

Committer threads drain one queue, one gathering at a time (two gathering at once would take
turns with the arrivals and split a batch in two): it takes the first waiting message, then
gathers more for up to ``BADGETRACK_GROUP_COMMIT_MS`` or until ``BADGETRACK_GROUP_COMMIT_MAX``
are in hand, and runs the batch while the next committer gathers. At a moderate rate, when at
least 2 arrivals are expected within ``BADGETRACK_GROUP_COMMIT_MAX_WAIT_MS`` (8 ms) at the
recent arrival rate, it keeps gathering past the window while each message comes within 1.5 mean
gaps of the previous one, up to that bound from the first: at 333 uplinks/s (3 ms apart) a
2 ms window alone closes before the next uplink arrives, so a batch held only what queued while
the previous one was stored (2.1-2.9 uplinks on the bench), each batch paying a transaction's
fixed cost (about 1.1 ms of our CPU and 0.5-0.6 ms of PostgreSQL's, bench/batch_cost.py). A closed loop of
clients that all wait on the batch sends nothing more: the gap passes and the batch goes.
Messages that arrive while batches are being stored wait in the queue and form the next ones,
so under load batches grow by themselves; on a nearly idle server only the window applies (it
then adds at most that much latency). Arrival order in the queue is
the batch's order, which ``ingest_batch`` keeps per badge. On PostgreSQL
``BADGETRACK_GROUP_COMMIT_WORKERS`` (2) batches are stored at once: a batch spends much of its
time waiting for its round trips and its commit, and one committer alone would leave the
database idle meanwhile. More committers split the same arrivals into smaller batches: a batch
costs about 2 ms of our CPU whatever it holds (its round trips through SQLAlchemy and psycopg)
plus about 0.35 ms per uplink, so 4 committers (batches of 6 in the steady-state bench) spent
1.3 ms per uplink where 2 (batches of 12) spend 1.0 ms. Two batches holding uplinks of one
badge are serialised by its row lock, and a later one committing first makes the earlier one
late, which the replay puts in place: the track is the same, as with concurrent requests without
group commit. SQLite has one writer: one committer.

A webhook request waits on an asyncio future of its event loop (``ingest_async``), not on a
thread future wrapped for the loop: a batch's answers reach each loop in one
``call_soon_threadsafe``, where wrapping cost a thread future, a chained asyncio future and a
wake-up of the loop per request (together about a tenth of the server's time per uplink).

With the lock statement drawing the batch's uplink ids and the mapped facilities of its badges'
applications, a steady-state batch on PostgreSQL is 5 round trips: the pool's pre-ping, BEGIN
(psycopg waits for it), the SET LOCAL and the lock in one pipeline, the three writes (raw rows,
chunks, badge updates) in one pipeline after the filter steps, and COMMIT (it was 8: the SET, the
lock and each write had a round trip of their own; ``Pipeline._batch``, ``app.db.sql``).

``BADGETRACK_GROUP_COMMIT_MAX=1`` turns it off: ``ingest`` calls the pipeline in the caller's
thread (one transaction per uplink, several in parallel), as before group commit.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from concurrent.futures import Future

from starlette.concurrency import run_in_threadpool

from app.common import metrics
from app.pipeline.ingest import IngestOutcome, IngestRequest, Pipeline
from ingest.messages import NetworkEvent, NetworkUplink

log = logging.getLogger(__name__)

_STOP = None

# Who waits for a message's outcome: a thread (``submit``) or a task of an event loop (``ingest_async``).
_Waiter = Future[IngestOutcome] | asyncio.Future[IngestOutcome]
_Item = tuple[IngestRequest, _Waiter]
_Settled = list[tuple["asyncio.Future[IngestOutcome]", IngestOutcome | Exception]]


class GroupCommit:
    """Thread-safe; one per process, in front of its ``Pipeline``. ``close()`` stores what was
    handed in before it and stops the committer threads (started by the first ``submit``)."""

    def __init__(self, pipeline: Pipeline, *, window_ms: float, max_batch: int, workers: int = 1,
                 max_wait_ms: float = 0.0) -> None:
        self._pipeline = pipeline
        self._workers = workers
        self._window_s = window_ms / 1000.0
        self._max_wait_s = max(self._window_s, max_wait_ms / 1000.0)
        self._max_batch = max_batch
        self._queue: queue.SimpleQueue[_Item | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        # One committer gathers at a time: two waiting on the queue at once would take turns with
        # its arrivals and split one batch into two. The others store meanwhile.
        self._gathering = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._closed = False
        # The arrival rate: messages handed in (counted under _lock), sampled by the gatherer.
        self._arrived = 0
        self._rate_mark = (time.monotonic(), 0)
        self._rate_per_s = 0.0

    @classmethod
    def from_pipeline(cls, pipeline: Pipeline) -> GroupCommit:
        settings = pipeline.settings
        workers = settings.group_commit_workers if pipeline.dialect_name == "postgresql" else 1
        return cls(pipeline, window_ms=settings.group_commit_ms, max_batch=settings.group_commit_max,
                   workers=workers, max_wait_ms=settings.group_commit_max_wait_ms)

    @property
    def enabled(self) -> bool:
        return self._max_batch > 1

    @property
    def pipeline(self) -> Pipeline:
        return self._pipeline

    def submit(
        self, message: NetworkUplink | NetworkEvent, *, key_facility_id: int | None = None
    ) -> Future[IngestOutcome]:
        """Queue ``message``; the future resolves after the commit that holds it (or with the
        exception ``Pipeline.ingest`` would raise for it). Never blocks."""
        future: Future[IngestOutcome] = Future()
        request = IngestRequest(message, key_facility_id)
        if not self._enqueue(request, future):  # after close (shutdown): stored alone, in this thread
            self._resolve([(request, future)], self._pipeline.ingest_batch([request]))
        return future

    def ingest(self, message: NetworkUplink | NetworkEvent, *, key_facility_id: int | None = None) -> IngestOutcome:
        """``Pipeline.ingest``'s contract, batched with concurrent callers; blocks until committed."""
        if not self.enabled:
            return self._pipeline.ingest(message, key_facility_id=key_facility_id)
        return self.submit(message, key_facility_id=key_facility_id).result()

    async def ingest_async(
        self, message: NetworkUplink | NetworkEvent, *, key_facility_id: int | None = None
    ) -> IngestOutcome:
        """``ingest`` for a task of an event loop: awaits the commit without holding a thread."""
        if not self.enabled:
            return await run_in_threadpool(self._pipeline.ingest, message, key_facility_id=key_facility_id)
        future: asyncio.Future[IngestOutcome] = asyncio.get_running_loop().create_future()
        request = IngestRequest(message, key_facility_id)
        if not self._enqueue(request, future):  # after close (shutdown): stored alone, in a thread
            result = (await run_in_threadpool(self._pipeline.ingest_batch, [request]))[0]
            if isinstance(result, Exception):
                raise result
            return result
        return await future

    def _enqueue(self, request: IngestRequest, waiter: _Waiter) -> bool:
        """Hand ``request`` to the committers (started on first use); False once closed."""
        with self._lock:
            if self._closed:
                return False
            if not self._threads:
                self._threads = [threading.Thread(target=self._run, name=f"group-commit-{index}", daemon=True)
                                 for index in range(self._workers)]
                for thread in self._threads:
                    thread.start()
            self._arrived += 1
            self._queue.put((request, waiter))
            return True

    def close(self, timeout_s: float = 30.0) -> None:
        with self._lock:
            self._closed = True
            threads = list(self._threads)
        for _thread in threads:
            self._queue.put(_STOP)  # one per committer, after everything handed in before
        deadline_s = time.monotonic() + timeout_s
        for thread in threads:
            thread.join(max(0.0, deadline_s - time.monotonic()))

    # ------------------------------------------------------------------ committer thread

    def _run(self) -> None:
        stopping = False
        while not stopping:
            with self._gathering:
                batch, stopping = self._gather()
            if batch:
                self._store(batch)

    def arrival_rate(self, now_s: float) -> float:
        """Messages handed in per second, recently: a rate over spans of >= 0.25 s, smoothed."""
        mark_s, mark_count = self._rate_mark
        if now_s - mark_s >= 0.25:
            arrived = self._arrived
            rate = (arrived - mark_count) / (now_s - mark_s)
            # A span longer than a second says less about now: the older estimate fades.
            weight = 0.5 if now_s - mark_s < 1.0 else 1.0
            self._rate_per_s = weight * rate + (1.0 - weight) * self._rate_per_s
            self._rate_mark = (now_s, arrived)
        return self._rate_per_s

    def gap_wait_s(self, rate_per_s: float) -> float | None:
        """How long a batch waits for its next message beyond the window: 1.5 mean gaps at the
        arrival rate, while it is worth it (at least 2 arrivals expected within the bound);
        None: the window alone."""
        if self._max_wait_s <= self._window_s or rate_per_s * self._max_wait_s < 2.0:
            return None
        return 1.5 / rate_per_s

    def _gather(self) -> tuple[list[_Item], bool]:
        """(the next batch, whether a stop came): the first waiting message, then more until the
        batch is full, or the window has passed and (at a moderate rate) the next message is
        later than 1.5 mean gaps, or ``max_wait`` has passed since the first."""
        first = self._queue.get()
        if first is _STOP:
            return [], True
        batch = [first]
        started_s = time.monotonic()
        window_end_s = started_s + self._window_s
        gap_s = self.gap_wait_s(self.arrival_rate(started_s))
        bound_s = started_s + self._max_wait_s
        last_s = started_s
        while len(batch) < self._max_batch:
            deadline_s = window_end_s if gap_s is None else min(bound_s, max(window_end_s, last_s + gap_s))
            try:
                remaining_s = deadline_s - time.monotonic()
                item = self._queue.get(timeout=remaining_s) if remaining_s > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if item is _STOP:
                return batch, True
            batch.append(item)
            last_s = time.monotonic()
        return batch, False

    def _store(self, batch: list[_Item]) -> None:
        metrics.record_group_commit(len(batch))
        try:
            results = self._pipeline.ingest_batch([request for request, _future in batch])
        except Exception as error:  # noqa: BLE001 - a bug; every caller must still get an answer
            log.exception("group commit failed", extra={"batch_size": len(batch)})
            results = [error] * len(batch)
        self._resolve(batch, results)

    @staticmethod
    def _resolve(batch: list[_Item], results: list[IngestOutcome | Exception]) -> None:
        """Each waiter gets its result: threads' futures here, each event loop's in one callback."""
        by_loop: dict[asyncio.AbstractEventLoop, _Settled] = {}
        for (_request, waiter), result in zip(batch, results, strict=True):
            if isinstance(waiter, asyncio.Future):
                by_loop.setdefault(waiter.get_loop(), []).append((waiter, result))
            elif waiter.cancelled():  # its caller gave up; setting it would raise in this thread
                continue
            elif isinstance(result, Exception):
                waiter.set_exception(result)
            else:
                waiter.set_result(result)
        for loop, settled in by_loop.items():
            try:
                loop.call_soon_threadsafe(_settle, settled)
            except RuntimeError:  # that loop is closed: its server is gone, no one to answer
                log.warning("group commit: answers to a closed event loop dropped", extra={"count": len(settled)})


def _settle(settled: _Settled) -> None:
    """In the waiters' event loop: each future its result (one whose request went away is skipped)."""
    for future, result in settled:
        if future.done():
            continue
        if isinstance(result, Exception):
            future.set_exception(result)
        else:
            future.set_result(result)
