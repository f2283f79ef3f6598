"""Shared helpers of the storage tests: simulated walks as network-server messages."""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from typing import TypeVar

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from app.db.engine import make_engine, make_session_factory
from app.db.models import Badge, TrackChunk
from app.pipeline.ingest import Pipeline
from app.settings import Settings
from fusion.geodesy import LocalFrame
from fusion.simulator import SimulatedWalk, fleet_scenario, simulate
from ingest.codec import encode_uplink
from ingest.messages import NetworkUplink

ORIGIN = (-27.6008, -48.5194)
FRAME = LocalFrame(*ORIGIN)
START_S = 1_781_000_000  # 2026-06-09T10:13:20Z

T = TypeVar("T")


def make_settings(database_url: str, **overrides: object) -> Settings:
    values: dict[str, object] = {"DATABASE_URL": database_url, "BADGETRACK_ORIGIN": f"{ORIGIN[0]},{ORIGIN[1]}"}
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


@contextmanager
def pipeline_for(database_url: str, **overrides: object) -> Iterator[tuple[Pipeline, sessionmaker[Session], Engine]]:
    engine = make_engine(database_url)
    factory = make_session_factory(engine)
    try:
        yield Pipeline(factory, make_settings(database_url, **overrides)), factory, engine
    finally:
        engine.dispose()


def walk(index: int = 0, duration_s: float = 600.0, start_s: int = START_S) -> SimulatedWalk:
    return simulate(fleet_scenario(index, duration_s), seed=index + 11, start_time_s=start_s, frame=FRAME)


def messages(
    sim: SimulatedWalk, dev_eui: str, *, first_f_cnt: int = 0, application_id: str | None = "badges-app",
    delay_s: float = 3.0,
) -> list[NetworkUplink]:
    """One TTN-like uplink message per simulated uplink, received ``delay_s`` after its end."""
    out = []
    for index, uplink in enumerate(sim.uplinks):
        received = datetime.fromtimestamp(uplink.end_s + delay_s, tz=UTC)
        out.append(uplink_message(dev_eui, encode_uplink(uplink), f_cnt=first_f_cnt + index,
                                  received_at=received, application_id=application_id))
    return out


def uplink_message(
    dev_eui: str, payload: bytes, *, f_cnt: int | None = 1, f_port: int | None = 1,
    received_at: datetime | None = None, application_id: str | None = "badges-app",
) -> NetworkUplink:
    received_at = received_at or datetime.fromtimestamp(START_S, tz=UTC)
    return NetworkUplink(
        network="ttn", dev_eui=dev_eui, application_id=application_id, f_cnt=f_cnt, f_port=f_port,
        payload=payload, received_at=received_at,
        raw={"end_device_ids": {"dev_eui": dev_eui.upper()}, "uplink_message": {"f_cnt": f_cnt}},
    )


def later(message: NetworkUplink, seconds: float) -> NetworkUplink:
    """The same message received ``seconds`` later (a late delivery)."""
    return dataclasses.replace(message, received_at=message.received_at + timedelta(seconds=seconds))


def stored_chunks(factory: sessionmaker[Session], dev_eui: str) -> list[tuple[object, ...]]:
    """Every chunk row of the badge as comparable bytes (uplink ids excluded: they differ by arrival)."""
    with factory() as session:
        badge = session.scalars(select(Badge).where(Badge.dev_eui == dev_eui)).one()
        rows = session.execute(
            select(TrackChunk.t_start, TrackChunk.t_end, TrackChunk.n_points, TrackChunk.time_s, TrackChunk.lat_deg,
                   TrackChunk.lon_deg, TrackChunk.heading_deg, TrackChunk.accuracy_m, TrackChunk.state_after)
            .where(TrackChunk.badge_id == badge.id)
            .order_by(TrackChunk.t_start, TrackChunk.t_end)
        ).all()
        return [tuple(row) for row in rows]


def badge_row(factory: sessionmaker[Session], dev_eui: str) -> Badge:
    with factory() as session:
        return session.scalars(select(Badge).where(Badge.dev_eui == dev_eui)).one()


def ingest_all(pipeline: Pipeline, items: Sequence[NetworkUplink]) -> list[str]:
    return [pipeline.ingest(item).status for item in items]


def shuffle_locally(items: Sequence[T], window: int, seed: int) -> list[T]:
    """``items`` reordered within consecutive blocks of ``window``: the reordering a network
    server and concurrent webhook requests produce (near, never far, from the sending order)."""
    rng = random.Random(seed)
    out: list[T] = []
    for start in range(0, len(items), window):
        block = list(items[start:start + window])
        rng.shuffle(block)
        out.extend(block)
    return out
