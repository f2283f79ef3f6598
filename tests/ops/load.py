"""Webhook load for the operations tests: threads posting TTS uplinks of their own badge, one after
the other, recording what each request got."""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime

import httpx

from fusion.uplink import Segment, Uplink
from ingest.codec import encode_uplink
from ingest.ttn import ttn_uplink_body


@dataclass(frozen=True)
class Answer:
    dev_eui: str
    f_cnt: int
    status: int | None  # None: no HTTP answer at all (see error)
    elapsed_s: float
    retry_after: str | None = None
    error: str | None = None
    sent_at: float = 0.0  # time.monotonic() when the request began


@dataclass
class WebhookLoad:
    """``threads`` badges posting to ``base_url`` until :meth:`stop`; ``fresh_connections``: a new
    TCP connection per request (what a restart test needs to see refused vs reset)."""

    base_url: str
    token: str
    threads: int = 4
    fresh_connections: bool = False
    answers: list[Answer] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _workers: list[threading.Thread] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _routed_away: threading.Event = field(default_factory=threading.Event)

    def start(self) -> WebhookLoad:
        for _ in range(self.threads):
            worker = threading.Thread(target=self._post_loop, args=(secrets.token_hex(8),), daemon=True)
            worker.start()
            self._workers.append(worker)
        return self

    def stop(self) -> list[Answer]:
        self._stop.set()
        for worker in self._workers:
            worker.join(timeout=30)
        with self._lock:
            return list(self.answers)

    def route_away(self) -> None:
        """Send nothing more (a load balancer that took the server out of rotation)."""
        self._routed_away.set()

    def count(self, status: int) -> int:
        with self._lock:
            return sum(answer.status == status for answer in self.answers)

    def _post_loop(self, dev_eui: str) -> None:
        t0 = int(time.time()) - 6 * 3600
        headers = {"Authorization": f"Bearer {self.token}"}
        # A fresh connection per request without a fresh client: building one (its TLS context)
        # takes a loaded machine long enough to blur when the request really reached the server.
        limits = httpx.Limits(max_keepalive_connections=0) if self.fresh_connections else httpx.Limits()
        client = httpx.Client(base_url=self.base_url, headers=headers, timeout=10.0, limits=limits)
        f_cnt = 0
        try:
            while not self._stop.is_set():
                if self._routed_away.is_set():
                    self._stop.wait(0.05)
                    continue
                f_cnt += 1
                uplink = Uplink(t0=t0 + 30 * f_cnt, segments=(Segment(10, 30.0, 7.0, 2.0),))
                body = ttn_uplink_body(dev_eui=dev_eui, f_cnt=f_cnt, payload=encode_uplink(uplink),
                                       received_at=datetime.now(UTC))
                started = time.monotonic()
                try:
                    response = client.post("/api/v1/ingest/ttn", json=body)
                    answer = Answer(dev_eui, f_cnt, response.status_code, time.monotonic() - started,
                                    response.headers.get("retry-after"), sent_at=started)
                except httpx.HTTPError as error:
                    answer = Answer(dev_eui, f_cnt, None, time.monotonic() - started, error=type(error).__name__,
                                    sent_at=started)
                    time.sleep(0.05)
                with self._lock:
                    self.answers.append(answer)
        finally:
            client.close()
