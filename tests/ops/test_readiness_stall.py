"""``Readiness.database_stalled``, the ingest deadline's verdict, against a real PostgreSQL behind
the outage proxy: a database that answers everyone late (later than the probe time, even the
probe) while the process's connections keep getting answers is busy, not stalled; a database that
answers nothing is stalled, and is found so within the probe time of the check reaching it."""

from __future__ import annotations

import asyncio
import threading
import time

from sqlalchemy import text

from app.api.readiness import Readiness
from app.db.engine import make_engine
from tests.ops.outage import proxied_postgres

WINDOW_S = 0.4
ANSWER_DELAY_S = 0.6  # longer than the window: the probe alone cannot answer in time


def _busy(engine: object, stop: threading.Event, delay_s: float) -> None:
    """One of the process's connections at work: a query at a time, each answered (late)."""
    stop.wait(delay_s)
    while not stop.is_set():
        with engine.connect() as connection:  # type: ignore[attr-defined]
            connection.execute(text("SELECT 1")).scalar()


def test_busy_is_not_stalled_and_stalled_is_found_in_time() -> None:
    with proxied_postgres() as database:
        engine = make_engine(database.proxied_url)
        readiness = Readiness(engine, {})
        stop = threading.Event()
        # Ten pooled connections (the pool's size), each a query at a time: pre-ping, BEGIN, the query
        # and ROLLBACK, 2.4 s at 0.6 s an answer, staggered: one back in the pool every 0.24 s.
        workers = [threading.Thread(target=_busy, args=(engine, stop, 0.24 * index), daemon=True)
                   for index in range(10)]
        try:
            assert asyncio.run(readiness.database_problem()) is None  # its connection made
            held = [engine.connect() for _ in workers]  # connected before the database slows down
            for connection in held:
                connection.close()
            database.proxy.slow(ANSWER_DELAY_S)
            for worker in workers:
                worker.start()
            time.sleep(5.0)
            started = time.monotonic()
            busy_verdict = asyncio.run(readiness.database_stalled(WINDOW_S))
            busy_s = time.monotonic() - started
            # What the check alone said (the old verdict): no answer within the window.
            alone = asyncio.run(readiness.database_problem(WINDOW_S))

            database.proxy.slow(0.0)
            time.sleep(2 * ANSWER_DELAY_S)
            database.proxy.stall()
            time.sleep(0.2)
            started = time.monotonic()
            stalled_verdict = asyncio.run(readiness.database_stalled(WINDOW_S))
            stalled_s = time.monotonic() - started
        finally:
            stop.set()
            database.proxy.resume()
            for worker in workers:
                worker.join(timeout=10)
            readiness.close()
            engine.dispose()

    assert alone is not None and "not answering" in alone
    assert busy_verdict is None, busy_verdict
    assert ANSWER_DELAY_S - 0.1 < busy_s < 3 * ANSWER_DELAY_S, busy_s  # it waited for the late answer
    assert stalled_verdict is not None and "not answering" in stalled_verdict
    assert stalled_s < WINDOW_S + 0.3, stalled_s
    print(f"\nbusy (answers {ANSWER_DELAY_S} s late): answering, after {busy_s:.2f} s; "
          f"stalled: '{stalled_verdict}' after {stalled_s:.2f} s")
