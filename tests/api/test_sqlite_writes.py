"""SQLite (the embedded default) lets one writer at a time in. A request that reads and then
writes in a deferred transaction fails at once ("database is locked", no busy wait) when
another writer commits in between (its snapshot is stale): the offline checker, the ingest, a
key's last-use stamp. Every write request therefore takes the writer lock when its transaction
begins and waits for it (app/api/deps.py); this test makes the other writer hold the lock
across the request's read, the interleaving that gave a 500 in CI."""

from __future__ import annotations

import sqlite3
import tempfile
import threading
import time
from pathlib import Path

import httpx

from app.api.app import create_app
from tests.api.conftest import OPERATOR_TOKEN, make_settings
from tests.live_server import live_server


def test_a_write_request_waits_for_another_writer_instead_of_failing() -> None:
    from app.db.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="bt-sqlite-writes-") as tmp:
        path = Path(tmp) / "writes.db"
        upgrade(f"sqlite:///{path}")
        app = create_app(make_settings(f"sqlite:///{path}"))
        with live_server(app) as base_url, httpx.Client(
                base_url=base_url, headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=60) as operator:
            assert operator.get("/api/v1/facilities").status_code == 200  # the default facility exists
            for attempt in range(3):
                holding, done = threading.Event(), threading.Event()
                thread = threading.Thread(target=_hold_the_writer_lock, args=(path, holding, done))
                thread.start()
                assert holding.wait(10)
                response = operator.post("/api/v1/keys", json={"name": f"while-locked-{attempt}", "role": "admin",
                                                               "facility_id": 1})
                thread.join(10)
                assert done.is_set()
                assert response.status_code == 201, response.text


def _hold_the_writer_lock(path: Path, holding: threading.Event, done: threading.Event) -> None:
    """Another writer: takes the lock, writes, keeps it 0.5 s (the request reads meanwhile, WAL
    lets it, then wants to write), commits."""
    connection = sqlite3.connect(path, isolation_level=None, timeout=30)
    connection.execute("BEGIN IMMEDIATE")
    connection.execute("UPDATE facilities SET timezone = timezone")
    holding.set()
    time.sleep(0.5)
    connection.execute("COMMIT")
    connection.close()
    done.set()
