"""Database side of webhook delivery: the start cursor, the claim (lease) and the compare-and-set
updates after an attempt. Every function is one short transaction; none is open during HTTP.

A subscription is delivered by one worker at a time: :func:`claim_due` sets ``leased_until`` on
rows that are due and not leased (``SELECT ... FOR UPDATE SKIP LOCKED`` on PostgreSQL so that
concurrent workers skip each other's rows instead of waiting; on SQLite the claiming transaction
holds the one writer lock), and the UPDATE repeats the "not leased" condition, so a row is
claimed by whoever's UPDATE matched it.
After the HTTP calls, :func:`record_success` / :func:`record_failure` move the cursor only if it
still has the value the worker started from (a lease that expired during a very slow delivery,
and another worker that took over, make the late one's update a no-op instead of a rewind).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import ColumnElement, Engine, and_, func, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.db.engine import writer_engine
from app.db.models import Alert, Subscription


@dataclass(frozen=True, slots=True)
class Claimed:
    """What a worker needs to deliver one subscription, read while claiming it."""

    id: int
    facility_id: int
    url: str
    secret: str
    types: frozenset[str] | None  # None: every type
    cursor: int
    failures: int


def current_max_alert_id(session: Session) -> int:
    """Where a new subscription starts: after every alert that exists (no history flood)."""
    return int(session.scalar(select(func.coalesce(func.max(Alert.id), 0))) or 0)


def _due(now: datetime) -> ColumnElement[bool]:
    return and_(
        Subscription.active.is_(True),
        or_(Subscription.next_attempt_at.is_(None), Subscription.next_attempt_at <= now),
        or_(Subscription.leased_until.is_(None), Subscription.leased_until <= now),
    )


def claim_due(
    session_factory: sessionmaker[Session], *, now: datetime, lease_s: float, horizon: int, limit: int
) -> list[Claimed]:
    """Claim up to ``limit`` due subscriptions that have an alert of their facility after their
    cursor and at or below ``horizon`` (ids above it may still be filled in below, see the worker).

    The candidates are read first without any lock (the common case, every poll: nothing due);
    only when there are some does a writing transaction claim them. On SQLite that transaction
    takes the writer lock at BEGIN (``writer_engine``): a deferred one that read and then wrote
    would fail at once with SQLITE_BUSY whenever the ingest wrote in between.
    """
    pending = select(Alert.id).where(
        Alert.facility_id == Subscription.facility_id, Alert.id > Subscription.cursor, Alert.id <= horizon
    ).exists()
    candidates_query = select(Subscription.id).where(_due(now), pending).order_by(Subscription.id).limit(limit)
    with session_factory() as session:
        candidates = list(session.scalars(candidates_query))
        engine = session.get_bind()
    if not candidates:
        return []
    assert isinstance(engine, Engine)
    claimed = []
    with Session(writer_engine(engine), expire_on_commit=False) as session:
        rows = list(session.scalars(
            select(Subscription).where(Subscription.id.in_(candidates), _due(now)).order_by(Subscription.id)
            .with_for_update(skip_locked=True)
        ))
        for row in rows:
            result = session.execute(
                update(Subscription)
                .where(Subscription.id == row.id, _due(now))
                .values(leased_until=now + timedelta(seconds=lease_s))
                .execution_options(synchronize_session=False)
            )
            if getattr(result, "rowcount", 0) == 1:
                claimed.append(Claimed(
                    row.id, row.facility_id, row.url, row.secret,
                    frozenset(row.types) if row.types is not None else None, int(row.cursor), int(row.failures),
                ))
        session.commit()
    return claimed


def record_progress(
    session_factory: sessionmaker[Session], subscription_id: int, old_cursor: int, new_cursor: int, *,
    now: datetime, lease_s: float,
) -> bool:
    """After each delivered alert: cursor moved on and the lease renewed (a crash now re-sends at
    most the alert in flight). False: the row changed under us (deleted, or another worker)."""
    with session_factory() as session:
        result = session.execute(
            update(Subscription)
            .where(Subscription.id == subscription_id, Subscription.cursor == old_cursor)
            .values(cursor=new_cursor, leased_until=now + timedelta(seconds=lease_s), last_success_at=now)
            .execution_options(synchronize_session=False)
        )
        session.commit()
    return getattr(result, "rowcount", 0) == 1


def record_success(
    session_factory: sessionmaker[Session], subscription_id: int, old_cursor: int, new_cursor: int
) -> bool:
    """End of a batch with no failure: cursor to ``new_cursor`` (skipped alerts included),
    failures cleared, lease released."""
    with session_factory() as session:
        result = session.execute(
            update(Subscription)
            .where(Subscription.id == subscription_id, Subscription.cursor == old_cursor)
            .values(cursor=new_cursor, failures=0, next_attempt_at=None, last_error=None, leased_until=None)
            .execution_options(synchronize_session=False)
        )
        session.commit()
    return getattr(result, "rowcount", 0) == 1


def record_failure(
    session_factory: sessionmaker[Session], subscription_id: int, old_cursor: int, new_cursor: int, *,
    error: str, retry_at: datetime,
) -> bool:
    """A delivery failed: cursor to ``new_cursor`` (what was skipped before the failed alert), one
    more consecutive failure, retry at ``retry_at``, lease released."""
    with session_factory() as session:
        result = session.execute(
            update(Subscription)
            .where(Subscription.id == subscription_id, Subscription.cursor == old_cursor)
            .values(cursor=new_cursor, failures=Subscription.failures + 1, next_attempt_at=retry_at,
                    last_error=error[:1000], leased_until=None)
            .execution_options(synchronize_session=False)
        )
        session.commit()
    return getattr(result, "rowcount", 0) == 1


def alerts_after(
    session: Session, facility_id: int, cursor: int, horizon: int, limit: int
) -> list[tuple[Alert, str]]:
    """The facility's alerts with ``cursor < id <= horizon`` in id order, with their DevEUI."""
    from app.alerts.body import alerts_with_badge

    query = (
        alerts_with_badge()
        .where(Alert.facility_id == facility_id, Alert.id > cursor, Alert.id <= horizon)
        .order_by(Alert.id)
        .limit(limit)
    )
    return [(alert, dev_eui) for alert, dev_eui in session.execute(query)]


def ids_after(session: Session, after: int, limit: int) -> list[tuple[int, datetime]]:
    """Alert ids (every facility) above ``after`` in order, with ``created_at``: the horizon scan."""
    query = select(Alert.id, Alert.created_at).where(Alert.id > after).order_by(Alert.id).limit(limit)
    return [(int(alert_id), created_at) for alert_id, created_at in session.execute(query)]


def lowest_active_cursor(session: Session) -> int | None:
    return session.scalar(select(func.min(Subscription.cursor)).where(Subscription.active.is_(True)))
