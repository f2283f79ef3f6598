"""MQTT ingestion: ChirpStack v4 and The Things Stack v3 integrations feeding the same pipeline.

Delivery guarantees, end to end:

* Subscriptions are QoS 1 on a persistent session (``clean_session=False``, a stable client id),
  so the broker keeps what arrives while we are down.
* Messages are acknowledged manually, only after the pipeline committed them (or decided they
  can never be processed). A message in flight when we stop or crash is redelivered by the broker
  on reconnect; the pipeline's dedup key makes that harmless. This is the MQTT twin of "the
  webhook answers 2xx only after commit".
* One badge's messages are processed in arrival order: messages are sharded over the worker
  threads by device (topic level 3 in both servers' topic trees), each worker drains one FIFO.
  Different badges proceed in parallel.
* A bad message never stops the loop: a payload that does not decode is stored by the pipeline
  as ``decode_error``; a message that is not a valid message of the server is logged with its
  topic and kept as an ``invalid`` network event; a transient database error is retried with
  backoff (unacknowledged, so nothing is lost if we stop meanwhile).
* paho's network thread reconnects with exponential backoff (1 s .. 60 s), also when the first
  connection attempt fails.
"""

from __future__ import annotations

import base64
import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import paho.mqtt.client as paho
from sqlalchemy.exc import DataError, OperationalError

from app.notify.mqtt import MqttOptions, make_client
from ingest.messages import MessageError, Network, NetworkEvent, NetworkUplink, is_dev_eui
from ingest.mqtt_topics import CHIRPSTACK_SUBSCRIPTION, TTS_SUBSCRIPTION, parse_mqtt

log = logging.getLogger(__name__)

# ChirpStack v4: application/{applicationId}/device/{devEui}/event/{up|join|status|ack|txack|log|...}
# The Things Stack v3: v3/{application-id}@{tenant-id}/devices/{device-id}/{up|join|down/...};
# parse_mqtt returns None for the topics that are not upstream events (e.g. down/push).
DEFAULT_TOPICS: tuple[str, ...] = (CHIRPSTACK_SUBSCRIPTION, TTS_SUBSCRIPTION)

_DB_RETRY_MAX_DELAY_S = 30.0
_STOP = object()


def _shard_key(topic: str) -> str:
    """The device part of the topic: level 3 in both ChirpStack's and The Things Stack's trees."""
    levels = topic.split("/")
    return "/".join(levels[:4]) if len(levels) > 3 else topic


def _network_of(topic: str) -> Network:
    return "ttn" if topic.startswith("v3/") else "chirpstack"


def _invalid_event(topic: str, payload: bytes, error: str) -> NetworkEvent:
    """A message that claims to be ours but is not valid: kept raw, for inspection."""
    levels = topic.split("/")
    dev_eui: str | None = None
    if _network_of(topic) == "chirpstack" and len(levels) > 3:
        if is_dev_eui(levels[3]):
            dev_eui = levels[3].lower()
    raw: dict[str, Any] = {"topic": topic, "error": error}
    try:
        text = payload.decode("utf-8")
        if "\x00" in text:
            raise UnicodeDecodeError("utf-8", payload, 0, 1, "NUL")
        raw["payload_text"] = text
    except UnicodeDecodeError:
        raw["payload_base64"] = base64.b64encode(payload).decode("ascii")
    return NetworkEvent(
        network=_network_of(topic),
        event="invalid",
        dev_eui=dev_eui,
        application_id=levels[1] if len(levels) > 1 else None,
        received_at=datetime.now(UTC),
        raw=raw,
    )


@dataclass
class MqttStats:
    """Counters, for logs and tests (written by workers under a lock)."""

    received: int = 0
    processed: int = 0  # committed by the pipeline (any outcome status)
    invalid: int = 0  # MessageError: not a valid message of the server
    not_ours: int = 0  # parse_mqtt returned None
    failed: int = 0  # unexpected errors (bugs): logged with traceback, kept raw, acknowledged
    statuses: dict[str, int] = field(default_factory=dict)


Parser = Callable[[str, bytes], NetworkUplink | NetworkEvent | None]


class MqttIngestService:
    """Subscribe, shard by device, feed the pipeline, acknowledge after commit.

    ``start()`` returns at once (paho's network thread keeps (re)connecting in the background);
    ``stop()`` stops taking messages, lets the workers finish and acknowledge what they hold,
    then disconnects. Messages not processed by then stay unacknowledged and are redelivered.
    """

    def __init__(
        self,
        pipeline: Any,
        options: MqttOptions,
        topics: Sequence[str] = DEFAULT_TOPICS,
        *,
        parser: Parser | None = None,
        on_outcome: Callable[[Any], None] | None = None,
    ) -> None:
        self._pipeline = pipeline
        self._options = options
        self._topics = tuple(topics)
        self._parse: Parser = parser or parse_mqtt
        self._on_outcome = on_outcome
        self._client = make_client(options, client_id=options.client_id, clean_session=False, manual_ack=True)
        self._client.on_connect = self._on_connect
        self._client.on_disconnect = self._on_disconnect
        self._client.on_subscribe = self._on_subscribe
        self._client.on_message = self._on_message
        self._queues: list[queue.SimpleQueue[Any]] = [queue.SimpleQueue() for _ in range(options.workers)]
        self._workers: list[threading.Thread] = []
        self._accepting = threading.Event()
        self._stopping = threading.Event()
        self.subscribed = threading.Event()
        self.stats = MqttStats()
        self._stats_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        for index, work in enumerate(self._queues):
            worker = threading.Thread(target=self._work, args=(work,), name=f"mqtt-worker-{index}", daemon=True)
            worker.start()
            self._workers.append(worker)
        self._accepting.set()
        log.info(
            "mqtt connecting",
            extra={"host": self._options.host, "port": self._options.port, "topics": ",".join(self._topics)},
        )
        self._client.connect_async(self._options.host, self._options.port, keepalive=self._options.keepalive_s)
        self._client.loop_start()

    def stop(self, timeout_s: float = 15.0) -> None:
        self._accepting.clear()
        self._stopping.set()
        for work in self._queues:
            work.put(_STOP)
        deadline = time.monotonic() + timeout_s
        for worker in self._workers:
            worker.join(timeout=max(0.0, deadline - time.monotonic()))
        self._client.disconnect()
        self._client.loop_stop()
        log.info("mqtt stopped", extra=self.counters())

    def wait_subscribed(self, timeout_s: float) -> bool:
        return self.subscribed.wait(timeout_s)

    def counters(self) -> dict[str, int]:
        with self._stats_lock:
            return {
                "received": self.stats.received,
                "processed": self.stats.processed,
                "invalid": self.stats.invalid,
                "not_ours": self.stats.not_ours,
                "failed": self.stats.failed,
            }

    # ------------------------------------------------------------------ paho callbacks (network thread)

    def _on_connect(self, client: paho.Client, userdata: Any, flags: Any, reason_code: Any, properties: Any) -> None:
        if reason_code.is_failure:
            log.error("mqtt connection refused", extra={"reason": str(reason_code)})
            return
        log.info("mqtt connected", extra={"session_present": bool(getattr(flags, "session_present", False))})
        client.subscribe([(topic, 1) for topic in self._topics])

    def _on_subscribe(self, client: paho.Client, userdata: Any, mid: int, reason_codes: Any, properties: Any) -> None:
        failed = [str(code) for code in reason_codes if code.is_failure]
        if failed:
            log.error("mqtt subscription refused", extra={"reasons": ",".join(failed)})
            return
        log.info("mqtt subscribed", extra={"topics": ",".join(self._topics)})
        self.subscribed.set()

    def _on_disconnect(
        self, client: paho.Client, userdata: Any, flags: Any, reason_code: Any, properties: Any
    ) -> None:
        self.subscribed.clear()
        if not self._stopping.is_set():
            log.warning("mqtt disconnected, reconnecting with backoff", extra={"reason": str(reason_code)})

    def _on_message(self, client: paho.Client, userdata: Any, message: paho.MQTTMessage) -> None:
        if not self._accepting.is_set():
            return  # stopping: left unacknowledged, the broker redelivers it next session
        with self._stats_lock:
            self.stats.received += 1
        item = (message.topic, bytes(message.payload), message.mid, message.qos)
        shard = zlib.crc32(_shard_key(message.topic).encode()) % len(self._queues)
        self._queues[shard].put(item)

    # ------------------------------------------------------------------ workers

    def _work(self, work: queue.SimpleQueue[Any]) -> None:
        while True:
            item = work.get()
            if item is _STOP:
                return
            topic, payload, mid, qos = item
            try:
                acknowledge = self._handle(topic, payload)
            except Exception as exc:  # noqa: BLE001 - the loop must survive any one message
                log.exception("mqtt message failed", extra={"topic": topic})
                self._count("failed")
                acknowledge = self._keep_raw(topic, payload, f"processing failed: {exc!r}")
            if acknowledge and qos > 0:
                self._client.ack(mid, qos)

    def _keep_raw(self, topic: str, payload: bytes, error: str) -> bool:
        """After a bug hit one message: keep it as an ``invalid`` event (reprocessable by hand)
        and acknowledge it, so that one poison message cannot stall the loop. If even that
        cannot be stored, something systemic is wrong: leave it unacknowledged (the broker
        redelivers it after a reconnect, and stops sending once its in-flight window is full -
        a pause, not a loss)."""
        try:
            self._pipeline.ingest(_invalid_event(topic, payload, error))
        except Exception:  # noqa: BLE001
            log.exception("mqtt message left unacknowledged", extra={"topic": topic})
            return False
        return True

    def _count(self, name: str, status: str | None = None) -> None:
        with self._stats_lock:
            setattr(self.stats, name, getattr(self.stats, name) + 1)
            if status is not None:
                self.stats.statuses[status] = self.stats.statuses.get(status, 0) + 1

    def _handle(self, topic: str, payload: bytes) -> bool:
        """Process one message; True when it may be acknowledged (done, or never processable)."""
        try:
            message = self._parse(topic, payload)
        except MessageError as exc:
            log.warning("invalid mqtt message", extra={"topic": topic, "reason": str(exc)})
            self._count("invalid")
            return self._ingest(_invalid_event(topic, payload, str(exc)), topic, payload, count=False)
        if message is None:
            self._count("not_ours")
            return True
        return self._ingest(message, topic, payload)

    def _ingest(
        self, message: NetworkUplink | NetworkEvent, topic: str, payload: bytes = b"", *, count: bool = True
    ) -> bool:
        delay_s = 0.5
        while True:
            try:
                outcome = self._pipeline.ingest(message)
            except DataError as exc:
                # Parsed, but the schema cannot hold a value of it (an over-long id): keep it raw.
                log.warning("mqtt message not storable", extra={"topic": topic, "error": str(exc.orig or exc)})
                if not count:
                    return True  # already the fallback record: nothing more to try
                self._count("invalid")
                error = f"not storable: {exc.orig or exc}"
                return self._ingest(_invalid_event(topic, payload, error), topic, payload, count=False)
            except OperationalError as exc:
                if self._stopping.is_set():
                    return False  # unacknowledged: redelivered after restart
                log.warning(
                    "database unavailable, retrying",
                    extra={"topic": topic, "delay_s": delay_s, "error": str(exc.orig or exc)},
                )
                self._stopping.wait(delay_s)
                delay_s = min(delay_s * 2.0, _DB_RETRY_MAX_DELAY_S)
                continue
            if count:
                self._count("processed", str(getattr(outcome, "status", "?")))
            log.debug(
                "mqtt ingested",
                extra={"topic": topic, "status": getattr(outcome, "status", None),
                       "uplink_id": getattr(outcome, "uplink_id", None)},
            )
            if self._on_outcome is not None:
                self._on_outcome(outcome)
            return True
