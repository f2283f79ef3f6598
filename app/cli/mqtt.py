"""``badgetrack mqtt``: the MQTT ingest service as a process, with its pipeline, live hub, alert
dispatcher and downlink sender, until SIGINT/SIGTERM."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Iterable
from contextlib import ExitStack

from app.cli.metrics import metrics_server
from app.db.engine import make_engine, make_session_factory
from app.notify.dispatch import AlertDispatcher
from app.notify.downlinks import DownlinkSender
from app.notify.live import LiveHub
from app.notify.mqtt import MqttOptions
from app.notify.push_policy import PushPolicy
from app.pipeline.group_commit import GroupCommit
from app.pipeline.ingest import Pipeline
from app.receive.mqtt import DEFAULT_TOPICS, MqttIngestService
from app.settings import Settings
from ingest.mqtt_topics import shared_subscription

log = logging.getLogger(__name__)

_STATS_INTERVAL_S = 60.0


def run_mqtt_service(settings: Settings, options: MqttOptions, topics: Iterable[str] | None = None,
                     *, metrics_address: tuple[str, int] | None = None) -> int:
    """``badgetrack mqtt``: run until SIGINT/SIGTERM, then stop gracefully; returns the exit code.
    ``metrics_address``: where to serve ``GET /metrics`` (None: not served)."""
    engine = make_engine(settings.database_url)
    pipeline = Pipeline(make_session_factory(engine), settings)
    pipeline.warm_up()
    # Positions reach `badgetrack serve`'s /api/v1/live only through Redis (another process).
    live = LiveHub.from_settings(settings)
    if live.redis_url is None:
        log.info("BADGETRACK_REDIS_URL not set: positions ingested over MQTT are not streamed on /api/v1/live")
    live.start()

    sender = DownlinkSender(mqtt=options, push_policy=PushPolicy.from_settings(settings))
    dispatcher = AlertDispatcher(live, make_session_factory(engine), sender,
                                 downlinks=settings.alert_downlinks)
    # With a share group, several processes split the messages; per-badge order across them is
    # kept by the badge row lock and the replay of late uplinks (docs/ingest.md).
    filters = tuple(shared_subscription(topic, settings.mqtt_share_group) for topic in (topics or DEFAULT_TOPICS))
    # The workers' concurrent messages share transactions (app/pipeline/group_commit.py).
    group_commit = GroupCommit.from_pipeline(pipeline)
    service = MqttIngestService(group_commit, options, filters, on_outcome=dispatcher.publish_outcome)
    stop = threading.Event()

    def _request_stop(signum: int, _frame: object) -> None:
        log.info("mqtt stop requested", extra={"signal": signal.Signals(signum).name})
        stop.set()

    previous = {sig: signal.signal(sig, _request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    exporter = ExitStack()
    try:
        if metrics_address is not None:
            exporter.enter_context(metrics_server(*metrics_address, settings.metrics_token))
        service.start()
        while not stop.wait(_STATS_INTERVAL_S):
            log.info("mqtt stats", extra=service.counters())
    finally:
        service.stop()
        group_commit.close()
        exporter.close()
        live.stop()
        dispatcher.close()
        sender.close()
        engine.dispose()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
