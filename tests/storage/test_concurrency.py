"""Concurrent ingestion: one badge's uplinks from several threads end equal to sequential
processing; different badges do not wait for each other on PostgreSQL."""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from itertools import zip_longest

import pytest
from sqlalchemy import select

from app.db.models import Badge
from app.pipeline.ingest import Pipeline
from ingest.messages import NetworkUplink
from tests.storage.helpers import ingest_all, messages, pipeline_for, shuffle_locally, stored_chunks, walk


def _drain(pipeline: Pipeline, items: list[NetworkUplink], threads: int) -> list[str]:
    """``threads`` workers take messages from one queue: arrival order is the queue's, but
    commits interleave (and reorder) freely, as with concurrent webhook requests."""
    work: queue.Queue[NetworkUplink] = queue.Queue()
    for item in items:
        work.put(item)
    statuses: list[str] = []
    errors: list[BaseException] = []
    lock = threading.Lock()

    def worker() -> None:
        while True:
            try:
                item = work.get_nowait()
            except queue.Empty:
                return
            try:
                status = pipeline.ingest(item).status
            except BaseException as error:  # noqa: BLE001 - reported below
                errors.append(error)
                return
            with lock:
                statuses.append(status)

    pool = [threading.Thread(target=worker) for _ in range(threads)]
    for thread in pool:
        thread.start()
    for thread in pool:
        thread.join(timeout=120)
    assert not errors, errors
    return statuses


def test_one_badge_from_many_threads_equals_sequential(database_url: str) -> None:
    sim = walk(50, 600.0)
    reference = messages(sim, "ff00000000000001")
    concurrent = messages(sim, "ff00000000000002")
    duplicates = concurrent[::7]  # also delivered twice, concurrently
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        assert set(ingest_all(pipeline, reference)) == {"processed"}
        delivery = shuffle_locally(concurrent + duplicates, 5, seed=50)
        statuses = _drain(pipeline, delivery, threads=4)
        assert statuses.count("duplicate") == len(duplicates)
        assert statuses.count("processed") == len(concurrent)
        assert stored_chunks(factory, "ff00000000000002") == stored_chunks(factory, "ff00000000000001")


def test_two_badges_in_parallel_equal_sequential(database_url: str) -> None:
    sims = [walk(51, 400.0), walk(52, 400.0)]
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        for index, sim in enumerate(sims):
            ingest_all(pipeline, messages(sim, f"ff0000000000001{index}"))
        streams = [messages(sim, f"ff0000000000002{i}") for i, sim in enumerate(sims)]
        mixed = [m for pair in zip_longest(*streams) for m in pair if m is not None]
        statuses = _drain(pipeline, mixed, threads=4)
        assert set(statuses) == {"processed"}
        for index in range(2):
            assert (stored_chunks(factory, f"ff0000000000002{index}")
                    == stored_chunks(factory, f"ff0000000000001{index}"))


def test_a_locked_badge_does_not_block_another_on_postgres(database_url: str) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("row-level locking is PostgreSQL's; SQLite has one writer by design")
    sims = {"ff00000000000031": walk(53, 60.0), "ff00000000000032": walk(54, 60.0)}
    with pipeline_for(database_url) as (pipeline, factory, _engine):
        first = {dev: messages(sim, dev) for dev, sim in sims.items()}
        for items in first.values():
            pipeline.ingest(items[0])
        with factory() as holder, holder.begin():
            holder.scalars(select(Badge).where(Badge.dev_eui == "ff00000000000031").with_for_update()).one()
            with ThreadPoolExecutor(2) as pool:
                blocked = pool.submit(pipeline.ingest, first["ff00000000000031"][1])
                free = pool.submit(pipeline.ingest, first["ff00000000000032"][1])
                assert free.result(timeout=20).status == "processed"
                time.sleep(0.3)
                assert not blocked.done()  # waits for the badge's row lock
                holder.rollback()
                assert blocked.result(timeout=20).status == "processed"
