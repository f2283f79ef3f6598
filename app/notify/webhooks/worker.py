"""The webhook delivery worker: a background thread of every ``badgetrack serve`` process.

Each cycle (every ``BADGETRACK_WEBHOOK_POLL_INTERVAL_S``, or at once after :meth:`wake`):

1. move the :class:`~app.notify.webhooks.horizon.Horizon` (alert ids below it are final);
2. claim due subscriptions with pending alerts (a lease, ``store.claim_due``), as
   many as there are free delivery threads, and hand each to a thread of its own: a slow or
   failing endpoint occupies one thread and never holds back the other subscriptions;
3. a delivery thread walks the facility's alerts after the cursor in id order: alerts whose type
   the subscription does not want are skipped (the cursor passes them), the others are POSTed
   one at a time, signed; a 2xx moves the cursor past the alert (compare-and-set on the old
   cursor, lease renewed), anything else stops the batch and schedules a retry after an
   exponential backoff (1 s, 2 s, 4 s, ... capped by ``BADGETRACK_WEBHOOK_MAX_BACKOFF_S``, plus
   up to 10 % jitter). The alert that failed is the next one tried: order is kept.

No database transaction is open during an HTTP call. Delivery is at-least-once: a process that
dies after the receiver answered 2xx but before the cursor moved re-sends that alert (receivers
deduplicate on ``X-Badgetrack-Alert-Id``).
"""

from __future__ import annotations

import json
import logging
import random
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import UTC, datetime, timedelta

import httpx
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.body import alert_json
from app.notify.webhooks import store
from app.notify.webhooks.horizon import Horizon
from app.notify.webhooks.signing import delivery_headers
from app.notify.webhooks.urlpolicy import UrlPolicy, guarded_client, parse_networks
from app.settings import Settings

log = logging.getLogger(__name__)

BATCH = 100  # alerts read per claimed subscription per cycle
DELIVERY_THREADS = 8
_ERROR_BODY_BYTES = 200


def backoff_s(failures: int, cap_s: float) -> float:
    """Seconds before attempt number ``failures + 1`` after ``failures`` consecutive failures."""
    base = min(cap_s, 2.0 ** min(max(failures - 1, 0), 30))
    return min(cap_s, base * (1.0 + random.uniform(0.0, 0.1)))


class WebhookWorker:
    """Delivers alerts to subscriptions until :meth:`stop`; ``poll_interval_s <= 0`` disables it."""

    def __init__(self, session_factory: sessionmaker[Session], settings: Settings,
                 *, poll_interval_s: float | None = None) -> None:
        self._session_factory = session_factory
        self.poll_interval_s = float(settings.webhook_poll_interval_s if poll_interval_s is None else poll_interval_s)
        self.timeout_s = settings.webhook_timeout_s
        self.max_backoff_s = settings.webhook_max_backoff_s
        # A lease outlives one request comfortably; it is renewed after every delivered alert.
        self.lease_s = 2 * self.timeout_s + 30.0
        self.policy = UrlPolicy(parse_networks(settings.webhook_allow_networks))
        self.horizon = Horizon(settings.webhook_gap_grace_s)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._in_flight: dict[int, Future[None]] = {}
        self._client: httpx.Client | None = None
        self.cycles = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        if self.poll_interval_s <= 0 or self._thread is not None:
            return
        self._stop.clear()
        self._client = guarded_client(self.policy, self.timeout_s)
        self._pool = ThreadPoolExecutor(max_workers=DELIVERY_THREADS, thread_name_prefix="webhook")
        self._thread = threading.Thread(target=self._run, name="webhooks", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Look for new alerts now instead of at the next poll (callable from any thread)."""
        self._wake.set()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.run_once()
            except SQLAlchemyError:
                log.exception("webhooks: cycle failed; retrying at the next poll")
            self.cycles += 1
            self._wake.wait(self.poll_interval_s)
            self._wake.clear()

    # ------------------------------------------------------------------ one cycle

    def run_once(self) -> None:
        """Advance the horizon, claim what is due, and start delivering it."""
        assert self._pool is not None
        self._in_flight = {sid: f for sid, f in self._in_flight.items() if not f.done()}
        free = DELIVERY_THREADS - len(self._in_flight)
        if free <= 0:
            return
        with self._session_factory() as session:
            horizon = self.horizon.advance(session)
        claimed = store.claim_due(
            self._session_factory, now=datetime.now(UTC), lease_s=self.lease_s, horizon=horizon, limit=free
        )
        for subscription in claimed:
            self._in_flight[subscription.id] = self._pool.submit(self._deliver_logged, subscription, horizon)

    def _deliver_logged(self, subscription: store.Claimed, horizon: int) -> None:
        try:
            self.deliver(subscription, horizon)
        except Exception:  # a bug must not kill the thread pool's worker silently
            log.exception("webhooks: delivery crashed", extra={"subscription": subscription.id})
            store.record_failure(
                self._session_factory, subscription.id, subscription.cursor, subscription.cursor,
                error="internal error while delivering", retry_at=self._retry_at(subscription.failures + 1),
            )

    def _retry_at(self, failures: int) -> datetime:
        return datetime.now(UTC) + timedelta(seconds=backoff_s(failures, self.max_backoff_s))

    def deliver(self, subscription: store.Claimed, horizon: int) -> None:
        """Deliver one claimed subscription's pending alerts (at most :data:`BATCH`), in id order."""
        assert self._client is not None
        with self._session_factory() as session:
            rows = store.alerts_after(session, subscription.facility_id, subscription.cursor, horizon, BATCH)
            payloads = [(alert.id, alert.type, alert_json(alert, dev_eui)) for alert, dev_eui in rows]
        persisted = subscription.cursor  # the cursor value in the database
        cursor = subscription.cursor  # past everything delivered or skipped so far
        for alert_id, alert_type, payload in payloads:
            if subscription.types is not None and alert_type not in subscription.types:
                cursor = alert_id
                continue
            body = json.dumps(payload, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
            headers = delivery_headers(subscription.secret, body, alert_id=alert_id, subscription_id=subscription.id)
            error = self._post(subscription.url, body, headers)
            if error is not None:
                failures = subscription.failures + 1
                store.record_failure(
                    self._session_factory, subscription.id, persisted, cursor, error=error,
                    retry_at=self._retry_at(failures),
                )
                log.warning("webhook delivery failed", extra={
                    "subscription": subscription.id, "alert": alert_id, "error": error, "failures": failures,
                })
                return
            cursor = alert_id
            if not store.record_progress(self._session_factory, subscription.id, persisted, cursor,
                                         now=datetime.now(UTC), lease_s=self.lease_s):
                log.info("webhooks: subscription changed during delivery; stopping", extra={
                    "subscription": subscription.id})
                return
            persisted = cursor
            log.info("webhook delivered", extra={"subscription": subscription.id, "alert": alert_id})
        store.record_success(self._session_factory, subscription.id, persisted, cursor)
        if len(payloads) == BATCH:
            self.wake()  # more pending: next cycle at once

    def _post(self, url: str, body: bytes, headers: dict[str, str]) -> str | None:
        """None when the receiver answered 2xx, else what went wrong (for ``last_error``)."""
        assert self._client is not None
        try:
            with self._client.stream("POST", url, content=body, headers=headers) as response:
                if response.is_success:
                    return None
                snippet = b""
                for chunk in response.iter_bytes():
                    snippet += chunk
                    if len(snippet) >= _ERROR_BODY_BYTES:
                        break
                text = snippet[:_ERROR_BODY_BYTES].decode("utf-8", "replace").strip()
                return f"HTTP {response.status_code}" + (f": {text}" if text else "")
        except (httpx.HTTPError, httpx.InvalidURL) as error:  # InvalidURL: a row older than the URL checks
            return f"{type(error).__name__}: {error}"
