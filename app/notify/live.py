"""The live message hub behind ``GET /api/v1/live``: publish/subscribe of positions (and alerts).

Why it looks the way it does:

* **Publishing never slows or fails an ingest.** ``publish`` is a non-blocking hand-off from
  any thread (the webhook route runs on the event loop, MQTT workers on their own threads): it
  either schedules delivery on the server's event loop or appends to a bounded outbox drained by
  a background thread. Nothing on that path does I/O, and every error is logged, not raised.
* **A slow client cannot hold anything up.** Every subscriber has a bounded queue; when a client
  lags (its socket does not drain), the oldest queued message is dropped and counted
  (``Subscription.dropped``, ``LiveHub.stats()``). For positions the newest message supersedes
  the older ones anyway.
* **Fan-out across processes.** ``badgetrack mqtt`` ingests in another process than
  ``badgetrack serve`` (and serve may run several workers). With ``BADGETRACK_REDIS_URL`` set,
  every message goes through one Redis pub/sub channel and each serving process delivers what it
  receives there to its own subscribers - including its own messages, so each arrives exactly
  once. Without Redis the hub is in-process only. While Redis is unreachable, messages are
  delivered to the publishing process's own subscribers (so a single ``serve`` keeps streaming),
  the outage is logged once, and reconnection is retried with backoff.
* **One message per badge per ingest.** An uplink carries ~30 s of motion, i.e. tens of track
  points; a dashboard only needs where the badge is now, so a position message is the latest
  new point of an ingest. Full tracks are the REST API's job. A late uplink replayed into the
  past recomputes every point after it, the badge's newest included: it publishes that newest
  point (never its own, older ones), and only when the replay changed it, so a dashboard does not
  keep a stale position until the next in-order uplink.
* **Alerts are one call** (:meth:`LiveHub.publish_alert`) once alerting exists: the hub routes
  by (type, facility, badge) and does not care what else a message holds.

Messages are serialised to JSON once per publish; the same text goes to every subscriber and is
the wire format on Redis, so receiving processes filter on the same fields.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from app.common import metrics
from app.common.time import rfc3339_ms

log = logging.getLogger(__name__)

POSITION = "position"
ALERT = "alert"
MUSTER = "muster"  # an evacuation's board (app/evacuations/watch.py)
MESSAGE_TYPES: frozenset[str] = frozenset({POSITION, ALERT, MUSTER})

DEFAULT_CHANNEL = "badgetrack:live"
# Per subscriber: at one message per badge per ~30 s uplink, 256 queued messages are a fleet of
# hundreds of badges' worth of backlog; a client further behind than that is better served by
# the newest positions than by a growing buffer.
DEFAULT_QUEUE_SIZE = 256
# Between ``publish`` and Redis (per process): ~10 s of a heavy ingest burst.
DEFAULT_OUTBOX_SIZE = 10_000
_REDIS_BATCH = 256
_REDIS_TIMEOUT_S = 1.0
_BACKOFF_MIN_S = 0.5
_BACKOFF_MAX_S = 30.0
_POLL_S = 0.25


def _finite(value: float, digits: int) -> float | None:
    number = float(value)
    return round(number, digits) if math.isfinite(number) else None


@dataclass(frozen=True, slots=True)
class LiveMessage:
    """One message of the stream: the routing fields and the JSON text clients receive."""

    type: str
    facility_id: int | None
    badge: str | None
    text: str

    @classmethod
    def make(cls, type_: str, facility_id: int | None, badge: str | None, body: Mapping[str, Any]) -> LiveMessage:
        """Serialise once; ``type``, ``facility_id`` and ``badge`` of the body are the routing fields."""
        if type_ not in MESSAGE_TYPES:
            raise ValueError(f"unknown live message type {type_!r}")
        badge = badge.lower() if badge else None
        data: dict[str, Any] = {"type": type_, **body, "facility_id": facility_id}
        if badge is not None:
            data["badge"] = badge
        return cls(type_, facility_id, badge, json.dumps(data, separators=(",", ":"), allow_nan=False))

    @classmethod
    def from_wire(cls, data: bytes | str) -> LiveMessage:
        """Parse a message received from Redis (another process's ``text``); ValueError if not one."""
        try:
            body = json.loads(data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"not JSON: {exc}") from None
        if not isinstance(body, dict):
            raise ValueError("not a JSON object")
        type_, facility_id, badge = body.get("type"), body.get("facility_id"), body.get("badge")
        if type_ not in MESSAGE_TYPES:
            raise ValueError(f"unknown type {type_!r}")
        if facility_id is not None and (not isinstance(facility_id, int) or isinstance(facility_id, bool)):
            raise ValueError("facility_id must be an integer or null")
        if badge is not None and not isinstance(badge, str):
            raise ValueError("badge must be a string or null")
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        return cls(type_, facility_id, badge.lower() if badge else None, text)


class _Outcome(Protocol):
    """What :meth:`LiveHub.publish_outcome` reads of ``app.pipeline.ingest.IngestOutcome``."""

    status: str
    dev_eui: str | None
    facility_id: int | None
    replayed: bool
    points: Any  # TrackArrays
    newest: Any  # TrackArrays | None: a replay's recomputed newest point, if it changed


def position_message(outcome: _Outcome) -> LiveMessage | None:
    """The position message of an ingest; None if it has none.

    In order: the uplink's latest new track point (a badge before its first fix has none). A
    replayed late uplink: the badge's recomputed newest point (``outcome.newest``), not the late
    uplink's own points, which lie in the past; None when the replay left it unchanged. Either
    way the message is the badge's newest point as committed, in the same shape.
    """
    if outcome.status != "processed" or not outcome.dev_eui:
        return None
    points = outcome.newest if outcome.replayed else outcome.points
    if points is None or len(points) == 0:
        return None
    latest = int(np.argmax(points.time_s))
    body = {
        "time": rfc3339_ms(float(points.time_s[latest])),
        "lat": float(points.lat_deg[latest]),
        "lon": float(points.lon_deg[latest]),
        "accuracy_m": _finite(points.accuracy_m[latest], 2),
        "heading_deg": _finite(points.heading_deg[latest], 2),
    }
    return LiveMessage.make(POSITION, outcome.facility_id, outcome.dev_eui, body)


@dataclass(frozen=True, slots=True)
class LiveFilter:
    """What a subscriber gets: its facility (fixed by its key), optionally narrowed badges/types.

    ``facility_id`` None means every facility (operators only). ``badges`` None means every badge
    of the facility; an empty set means none.
    """

    facility_id: int | None
    badges: frozenset[str] | None = None
    types: frozenset[str] = MESSAGE_TYPES

    def matches(self, message: LiveMessage) -> bool:
        if self.facility_id is not None and message.facility_id != self.facility_id:
            return False
        if message.type not in self.types:
            return False
        return self.badges is None or message.badge in self.badges

    def narrowed(self, badges: Iterable[str] | None, types: Iterable[str] | None) -> LiveFilter:
        """The same facility with new badge/type choices (a client cannot widen its facility)."""
        return replace(
            self,
            badges=None if badges is None else frozenset(badge.lower() for badge in badges),
            types=MESSAGE_TYPES if types is None else frozenset(types),
        )


class Subscription:
    """One subscriber's bounded, drop-oldest queue. Used on the hub's event loop only."""

    def __init__(self, live_filter: LiveFilter, max_queued: int) -> None:
        if max_queued < 1:
            raise ValueError("max_queued must be at least 1")
        self.filter = live_filter
        self.max_queued = max_queued
        self.dropped = 0  # messages lost because this subscriber lagged
        self.delivered = 0  # messages taken off the queue (sent)
        self.closed = False
        self._queue: deque[LiveMessage] = deque()
        self._wakeup = asyncio.Event()
        self._on_drop: Any = None

    def __len__(self) -> int:
        return len(self._queue)

    def offer(self, message: LiveMessage) -> None:
        if self.closed:
            return
        if len(self._queue) >= self.max_queued:
            self._queue.popleft()
            self.dropped += 1
            if self._on_drop is not None:
                self._on_drop(self)
        self._queue.append(message)
        self._wakeup.set()

    def get_nowait(self) -> LiveMessage | None:
        if not self._queue:
            return None
        self.delivered += 1
        return self._queue.popleft()

    async def get(self) -> LiveMessage | None:
        """The next message, waiting for one; None once the subscription is closed."""
        while not self._queue:
            if self.closed:
                return None
            self._wakeup.clear()
            await self._wakeup.wait()
        if self.closed:
            return None
        self.delivered += 1
        return self._queue.popleft()

    def close(self) -> None:
        self.closed = True
        self._queue.clear()
        self._wakeup.set()


class _Outbox:
    """Bounded, thread-safe, drop-oldest FIFO between ``publish`` and the Redis publisher thread."""

    def __init__(self, max_items: int) -> None:
        self._items: deque[LiveMessage] = deque()
        self._max_items = max_items
        self._condition = threading.Condition()
        self.dropped = 0

    def put(self, message: LiveMessage) -> None:
        with self._condition:
            if len(self._items) >= self._max_items:
                self._items.popleft()
                self.dropped += 1
            self._items.append(message)
            self._condition.notify()

    def take(self, max_items: int, timeout_s: float) -> list[LiveMessage]:
        with self._condition:
            if not self._items:
                self._condition.wait(timeout_s)
            batch: list[LiveMessage] = []
            while self._items and len(batch) < max_items:
                batch.append(self._items.popleft())
            return batch

    def wake(self) -> None:
        with self._condition:
            self._condition.notify_all()


@dataclass
class _Counters:
    published: int = 0  # publish() calls that produced a message
    delivered: int = 0  # message x matching subscriber, queued locally
    dropped: int = 0  # lost to slow subscribers (sum over subscribers, also closed ones)
    redis_published: int = 0
    redis_received: int = 0
    redis_errors: int = 0
    redis_malformed: int = 0
    errors: int = 0  # unexpected errors in publish (bugs), logged


class LiveHub:
    """Publish/subscribe of live messages, in-process or fanned out through Redis pub/sub.

    Lifecycle: ``start(loop)`` in the serving process (subscribers live on ``loop``; with Redis it
    also starts the publisher and listener threads); ``start()`` without a loop in a process that
    only publishes (``badgetrack mqtt``); ``stop()`` closes every subscription and the threads.
    Before ``start`` (and after ``stop``) publishing is a no-op.
    """

    def __init__(
        self,
        redis_url: str | None = None,
        *,
        channel: str = DEFAULT_CHANNEL,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        outbox_size: int = DEFAULT_OUTBOX_SIZE,
    ) -> None:
        self.redis_url = redis_url or None
        self.channel = channel
        self.queue_size = queue_size
        self._outbox = _Outbox(outbox_size)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._by_facility: dict[int | None, set[Subscription]] = {}
        self._subscriber_count = 0
        self._counters = _Counters()
        self._counter_lock = threading.Lock()
        self._running = False
        self._stopping = threading.Event()
        self._listening = threading.Event()
        self._threads: list[threading.Thread] = []

    @classmethod
    def from_settings(cls, settings: Any) -> LiveHub:
        return cls(
            getattr(settings, "redis_url", None),
            channel=getattr(settings, "redis_channel", DEFAULT_CHANNEL) or DEFAULT_CHANNEL,
        )

    # ------------------------------------------------------------------ lifecycle

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Begin publishing; with ``loop``, also deliver to subscribers on it."""
        if self._running:
            return
        self._loop = loop
        self._stopping.clear()
        self._running = True
        if self.redis_url is None:
            return
        self._spawn(self._publish_loop, "live-redis-publisher")
        if loop is not None:
            self._spawn(self._listen_loop, "live-redis-listener")

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close every subscription (clients get a close frame) and stop the Redis threads."""
        self._running = False
        self._stopping.set()
        self._outbox.wake()
        for subscriptions in self._by_facility.values():
            for subscription in subscriptions:
                subscription.close()
        deadline = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        self._threads.clear()
        self._listening.clear()

    def wait_listening(self, timeout_s: float) -> bool:
        """True once the Redis listener is subscribed (messages published from now on arrive)."""
        return self._listening.wait(timeout_s)

    def _spawn(self, target: Any, name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    # ------------------------------------------------------------------ subscribers (loop thread)

    def subscribe(self, live_filter: LiveFilter, *, max_queued: int | None = None) -> Subscription:
        subscription = Subscription(live_filter, max_queued or self.queue_size)
        subscription._on_drop = self._count_drop
        if self._stopping.is_set():
            subscription.close()  # the server is shutting down: the handler closes at once
        self._by_facility.setdefault(live_filter.facility_id, set()).add(subscription)
        self._subscriber_count += 1
        metrics.WEBSOCKET_CLIENTS.inc()
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        subscriptions = self._by_facility.get(subscription.filter.facility_id)
        if subscriptions is not None and subscription in subscriptions:
            subscriptions.discard(subscription)
            self._subscriber_count -= 1
            metrics.WEBSOCKET_CLIENTS.dec()
        subscription.close()

    def resubscribe(self, subscription: Subscription, live_filter: LiveFilter) -> None:
        """Change what a subscription gets (its facility stays: see :meth:`LiveFilter.narrowed`)."""
        if live_filter.facility_id != subscription.filter.facility_id:
            raise ValueError("a subscription cannot change its facility")
        subscription.filter = live_filter

    @property
    def subscriber_count(self) -> int:
        return self._subscriber_count

    def _count_drop(self, subscription: Subscription) -> None:
        with self._counter_lock:
            self._counters.dropped += 1
        metrics.LIVE_MESSAGES_DROPPED.inc()
        if subscription.dropped == 1 or subscription.dropped % 1000 == 0:
            log.warning(
                "live subscriber lagging: dropped oldest messages",
                extra={"dropped": subscription.dropped, "facility_id": subscription.filter.facility_id},
            )

    def _deliver(self, batch: list[LiveMessage]) -> None:
        """Queue ``batch`` for every matching subscriber (runs on the loop)."""
        delivered = 0
        everyone = self._by_facility.get(None, ())
        for message in batch:
            own = self._by_facility.get(message.facility_id, ()) if message.facility_id is not None else ()
            for group in (everyone, own):
                for subscription in group:
                    if subscription.filter.matches(message):
                        subscription.offer(message)
                        delivered += 1
        if delivered:
            with self._counter_lock:
                self._counters.delivered += delivered

    def _deliver_threadsafe(self, batch: list[LiveMessage]) -> None:
        loop = self._loop
        if loop is None or not batch or self._subscriber_count == 0:
            return
        try:
            loop.call_soon_threadsafe(self._deliver, batch)
        except RuntimeError:  # the loop is closed: the server is gone
            pass

    # ------------------------------------------------------------------ publishing (any thread)

    def publish(self, message: LiveMessage) -> None:
        """Hand ``message`` off for delivery; never blocks on I/O, never raises."""
        if not self._running:
            return
        with self._counter_lock:
            self._counters.published += 1
        if self.redis_url is None:
            self._deliver_threadsafe([message])
        else:
            self._outbox.put(message)

    def publish_outcome(self, outcome: _Outcome) -> None:
        """The position message of an ingest outcome, if it has one (see :func:`position_message`).

        Not even built when no one can receive it: no subscriber in this process and no Redis to
        hand it to other processes (once per uplink, building it is a real share of an ingest)."""
        if not self._running or (self.redis_url is None and self._subscriber_count == 0):
            return
        try:
            message = position_message(outcome)
            if message is not None:
                self.publish(message)
        except Exception:  # noqa: BLE001 - the live stream must never fail an ingest
            with self._counter_lock:
                self._counters.errors += 1
            log.exception("live: could not publish an ingest outcome", extra={"dev_eui": outcome.dev_eui})

    def publish_alert(self, facility_id: int | None, badge: str | None, alert: Mapping[str, Any]) -> None:
        """An alert (fields as ``GET /alerts``) to the facility's subscribers of type ``alert``."""
        try:
            self.publish(LiveMessage.make(ALERT, facility_id, badge, alert))
        except Exception:  # noqa: BLE001
            with self._counter_lock:
                self._counters.errors += 1
            log.exception("live: could not publish an alert", extra={"badge": badge})

    def stats(self) -> dict[str, int]:
        with self._counter_lock:
            counters = self._counters
            return {
                "subscribers": self._subscriber_count,
                "published": counters.published,
                "delivered": counters.delivered,
                "dropped": counters.dropped,
                "outbox_dropped": self._outbox.dropped,
                "redis_published": counters.redis_published,
                "redis_received": counters.redis_received,
                "redis_errors": counters.redis_errors,
                "redis_malformed": counters.redis_malformed,
                "errors": counters.errors,
            }

    def _count(self, name: str, amount: int = 1) -> None:
        with self._counter_lock:
            setattr(self._counters, name, getattr(self._counters, name) + amount)

    # ------------------------------------------------------------------ Redis threads

    def _redis_client(self, *, socket_timeout_s: float | None) -> Any:
        import redis  # imported here: only deployments that configure Redis need the package

        assert self.redis_url is not None  # the Redis threads run only when it is configured
        return redis.Redis.from_url(
            self.redis_url,
            socket_connect_timeout=_REDIS_TIMEOUT_S,
            socket_timeout=socket_timeout_s,
            socket_keepalive=True,
            health_check_interval=15,
        )

    def _publish_loop(self) -> None:
        """Drain the outbox to Redis; while Redis is down, deliver to this process's subscribers."""
        from redis.exceptions import RedisError

        client: Any = None
        retry_at = 0.0
        backoff_s = _BACKOFF_MIN_S
        down = False
        while True:
            batch = self._outbox.take(_REDIS_BATCH, _POLL_S)
            if not batch:
                if self._stopping.is_set():
                    break
                continue
            if time.monotonic() < retry_at:
                self._deliver_threadsafe(batch)
                continue
            try:
                if client is None:
                    client = self._redis_client(socket_timeout_s=_REDIS_TIMEOUT_S)
                pipe = client.pipeline(transaction=False)
                for message in batch:
                    pipe.publish(self.channel, message.text)
                pipe.execute()
                self._count("redis_published", len(batch))
                if down:
                    log.info("live: redis reachable again", extra={"channel": self.channel})
                    down, backoff_s = False, _BACKOFF_MIN_S
            except RedisError as exc:
                self._count("redis_errors")
                if not down:
                    log.warning(
                        "live: redis unavailable; delivering to this process's clients only",
                        extra={"error": str(exc), "channel": self.channel},
                    )
                down = True
                retry_at = time.monotonic() + backoff_s
                backoff_s = min(backoff_s * 2.0, _BACKOFF_MAX_S)
                self._deliver_threadsafe(batch)
            except Exception:  # noqa: BLE001 - a bug here must not end the thread
                self._count("errors")
                log.exception("live: redis publisher failed")
                self._deliver_threadsafe(batch)
        if client is not None:
            client.close()

    def _listen_loop(self) -> None:
        """Subscribe to the channel and deliver what arrives to this process's subscribers."""
        from redis.exceptions import RedisError

        backoff_s = _BACKOFF_MIN_S
        down = False
        while not self._stopping.is_set():
            client: Any = None
            pubsub: Any = None
            try:
                client = self._redis_client(socket_timeout_s=None)
                pubsub = client.pubsub()
                pubsub.subscribe(self.channel)
                while not self._stopping.is_set():
                    item = pubsub.get_message(timeout=_POLL_S)
                    batch: list[LiveMessage] = []
                    while item is not None and len(batch) < _REDIS_BATCH:
                        if item["type"] == "subscribe":
                            self._listening.set()
                            backoff_s = _BACKOFF_MIN_S
                            if down:
                                log.info("live: redis listener subscribed again", extra={"channel": self.channel})
                                down = False
                        elif item["type"] == "message":
                            try:
                                batch.append(LiveMessage.from_wire(item["data"]))
                            except ValueError as exc:
                                self._count("redis_malformed")
                                log.warning("live: ignoring a malformed message on the channel",
                                            extra={"error": str(exc), "channel": self.channel})
                        item = pubsub.get_message(timeout=0.0)
                    if batch:
                        self._count("redis_received", len(batch))
                        self._deliver_threadsafe(batch)
            except RedisError as exc:
                self._listening.clear()
                self._count("redis_errors")
                if not down:
                    log.warning("live: redis listener lost its connection; retrying",
                                extra={"error": str(exc), "channel": self.channel})
                down = True
                self._stopping.wait(backoff_s)
                backoff_s = min(backoff_s * 2.0, _BACKOFF_MAX_S)
            except Exception:  # noqa: BLE001
                self._listening.clear()
                self._count("errors")
                log.exception("live: redis listener failed")
                self._stopping.wait(backoff_s)
            finally:
                for resource in (pubsub, client):
                    if resource is not None:
                        try:
                            resource.close()
                        except Exception:  # noqa: BLE001 - best effort on a broken connection
                            pass
