"""A group-commit batch's own CPU, in-process: ``Pipeline.ingest_batch`` on batches of 1, 6 and 16
steady-state uplinks (badges that exist, in order), split into a fixed cost per batch and a cost
per uplink by a least-squares line through the per-batch CPU times.

What the committer thread spends (``time.thread_time``: SQLAlchemy, psycopg, the filter step, the
session), not PostgreSQL's backend. Sizes alternate in blocks (1, 6, 16, then 6, 16, 1, ...), so
that a shared machine's drifting load hits every size alike; the figure per size is the median
over blocks of the block's mean. ``--profile FILE`` writes a cProfile of the measured batches of
``--profile-size`` (pstats; e.g. ``python -m pstats FILE``).

Usage::

    .venv/bin/python bench/batch_cost.py --database-url postgresql+psycopg://postgres@127.0.0.1:5432/test \
        [--sizes 1,6,16] [--blocks 8] [--batches 12] [--badges 32] [--profile out.prof --profile-size 1]

A PostgreSQL URL is an admin URL: the run gets a fresh database of its own. A ``sqlite:///``
URL is used as given (a fresh file each run is the caller's business).

On PostgreSQL the run also measures the database's side of every batch: the on-CPU time of the
backends serving the run's database (``/proc/<pid>/schedstat``, nanoseconds, read before and
after each batch, outside the committer's CPU window), fitted the same way. A batch's commit and
its statements cost the backend something whatever the batch holds; this is that cost, which a
smaller batch pays per fewer uplinks.
"""

from __future__ import annotations

import argparse
import cProfile
import statistics
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from urllib.parse import urlsplit

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.db.migrate import upgrade  # noqa: E402
from app.pipeline.ingest import IngestOutcome, IngestRequest  # noqa: E402
from bench.ingest_ceiling import _processes  # noqa: E402
from ingest.messages import NetworkUplink  # noqa: E402
from tests.databases import fresh_postgres_database  # noqa: E402
from tests.storage.helpers import messages, pipeline_for, walk  # noqa: E402


@contextmanager
def _database(url: str) -> Iterator[str]:
    if url.startswith("postgresql"):
        with fresh_postgres_database(url, prefix="bt_batchcost") as fresh:
            upgrade(fresh)
            yield fresh
    else:
        upgrade(url)
        yield url


def backend_pids(database: str) -> list[int]:
    """The PostgreSQL backends serving ``database`` (their process title names it:
    ``postgres: 15/main: user database host(port) state``)."""
    pids = []
    for pid, (*_, command) in _processes().items():
        words = command.split()
        if len(words) >= 4 and words[0] == "postgres:" and database in words[2:4]:
            pids.append(pid)
    return pids


def on_cpu_s(pids: list[int]) -> float:
    """On-CPU seconds so far of ``pids`` (the first field of ``/proc/<pid>/schedstat``, in ns;
    a process gone meanwhile counts 0)."""
    total = 0
    for pid in pids:
        try:
            total += int(Path(f"/proc/{pid}/schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue
    return total / 1e9


def _fit(samples: list[tuple[int, float]]) -> tuple[float, float] | None:
    """Least squares: CPU per batch = fixed + size * per uplink; None with one size only."""
    mean_size = statistics.fmean(size for size, _ in samples)
    mean_cpu = statistics.fmean(spent for _, spent in samples)
    spread_size = sum((size - mean_size) ** 2 for size, _ in samples)
    if not spread_size:
        return None
    slope = sum((size - mean_size) * (spent - mean_cpu) for size, spent in samples) / spread_size
    return mean_cpu - slope * mean_size, slope


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database-url", required=True)
    parser.add_argument("--sizes", default="1,6,16")
    parser.add_argument("--blocks", type=int, default=8, help="blocks per size")
    parser.add_argument("--batches", type=int, default=12, help="batches per block")
    parser.add_argument("--badges", type=int, default=32)
    parser.add_argument("--profile", type=Path)
    parser.add_argument("--profile-size", type=int, default=1)
    args = parser.parse_args()
    sizes = [int(size) for size in args.sizes.split(",")]
    if max(sizes) > args.badges:
        parser.error("every batch holds distinct badges: --badges must be >= the largest size")
    needed = args.blocks * args.batches * sum(sizes)
    duration_s = 10.0 * (needed / args.badges + 20)  # the walks' uplinks come about every 10 s
    started = time.perf_counter()
    streams = [messages(walk(index, duration_s), f"bc{index:014x}") for index in range(args.badges)]
    print(f"{args.badges} walks of {duration_s:.0f} s simulated in {time.perf_counter() - started:.1f} s; "
          f"{needed} measured uplinks", flush=True)
    next_of = [0] * args.badges
    cursor = 0

    def take(size: int) -> list[NetworkUplink]:
        """``size`` distinct badges' next uplinks (round robin over the badges)."""
        nonlocal cursor
        picked = []
        for _ in range(size):
            badge = cursor % args.badges
            cursor += 1
            picked.append(streams[badge][next_of[badge]])
            next_of[badge] += 1
        return picked

    with _database(args.database_url) as url, pipeline_for(url) as (pipeline, _factory, _engine), \
            getattr(pipeline, "holding_connection", nullcontext)():  # as a committer (older trees: none)
        database = urlsplit(url).path.lstrip("/") if url.startswith("postgresql") else None
        backends: list[int] = []
        postgres_samples: list[tuple[int, float]] = []

        def run(items: list[NetworkUplink]) -> float:
            backend_before = on_cpu_s(backends) if backends else 0.0
            before = time.thread_time()
            results = pipeline.ingest_batch([IngestRequest(item) for item in items])
            spent = time.thread_time() - before
            if backends:
                postgres_samples.append((len(items), on_cpu_s(backends) - backend_before))
            bad = [result for result in results if not isinstance(result, IngestOutcome)
                   or result.status != "processed" or result.replayed]
            if bad:
                raise SystemExit(f"not a steady batch: {bad[:3]}")
            return spent

        # Warm-up: the badges created (first-seen), numba compiled, psycopg's prepared statements
        # (after 5 executions per connection) in place for every size.
        for size in [args.badges, *sizes * 8]:
            run(take(size))
        if database:  # the pool's connections are open now
            backends = backend_pids(database)
        profiler = cProfile.Profile(time.thread_time) if args.profile else None  # CPU, not waits
        per_size: dict[int, list[float]] = {size: [] for size in sizes}
        samples: list[tuple[int, float]] = []
        for block in range(args.blocks):
            for size in sizes[block % len(sizes):] + sizes[:block % len(sizes)]:
                profiling = profiler if profiler is not None and size == args.profile_size else None
                times = []
                for _ in range(args.batches):
                    items = take(size)
                    with profiling or nullcontext():
                        times.append(run(items))
                per_size[size].append(statistics.fmean(times))
                samples += [(size, spent) for spent in times]
        if profiler is not None:
            profiler.dump_stats(str(args.profile))
    pg_per_size = {size: [spent for n, spent in postgres_samples if n == size] for size in sizes}
    print("| batch size | ms CPU per batch (median of blocks) | ms CPU per uplink | spread of blocks "
          "| PostgreSQL ms per batch (mean) | PostgreSQL ms per uplink |")
    print("|---|---|---|---|---|---|")
    for size in sizes:
        median = statistics.median(per_size[size])
        spread = f"{min(per_size[size]) * 1e3:.2f}-{max(per_size[size]) * 1e3:.2f}"
        pg = (f" {statistics.fmean(pg_per_size[size]) * 1e3:.3f} | "
              f"{statistics.fmean(pg_per_size[size]) * 1e3 / size:.3f} |") if pg_per_size[size] else " | |"
        print(f"| {size} | {median * 1e3:.3f} | {median * 1e3 / size:.3f} | {spread} |{pg}")
    line = _fit(samples)
    if line:
        print(f"fit: {line[0] * 1e3:.3f} ms per batch + {line[1] * 1e3:.3f} ms per uplink "
              f"({len(samples)} batches, {args.blocks} blocks of {args.batches} per size)")
    pg_line = _fit(postgres_samples) if postgres_samples else None
    if pg_line:
        print(f"PostgreSQL (backends of the run's database, {len(backends)}): {pg_line[0] * 1e3:.3f} ms per batch "
              f"+ {pg_line[1] * 1e3:.3f} ms per uplink")


if __name__ == "__main__":
    main()
