"""Prometheus metrics of every badgetrack process (``GET /metrics``, ``badgetrack mqtt --metrics-port``).

The metrics are module-level objects of ``prometheus_client``, so that the few call sites that
feed them (the pipeline's entry point, the filter step, the alert dispatcher's peers, the webhook
worker, the downlink sender, the live hub) need no wiring. Under ``serve --workers N`` each worker
is its own process: ``prometheus_client``'s multi-process mode (``PROMETHEUS_MULTIPROC_DIR``, set
by ``serve`` before the workers start) keeps every worker's values in memory-mapped files of one
directory, and :func:`render` sums them, so any worker answers a scrape for all of them.

Gauges that every process computes alike from the database (live badges, subscription backlog)
report the most recent value of a live process; the WebSocket client gauge is summed over them.
"""

from __future__ import annotations

import os
from pathlib import Path

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.multiprocess import MultiProcessCollector

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
CONTENT_TYPE = CONTENT_TYPE_LATEST

# In multi-process mode every metric below opens its value file in the directory as it is
# defined: an operator's directory that does not exist yet is made here, not a traceback.
if os.environ.get(MULTIPROC_ENV):
    Path(os.environ[MULTIPROC_ENV]).mkdir(parents=True, exist_ok=True)

UPLINKS = Counter(
    "badgetrack_uplinks_total", "Uplinks committed by the pipeline, by network server and outcome",
    ["network", "outcome"],
)
NETWORK_EVENTS = Counter("badgetrack_network_events_total", "Network-server events (join, ack, status, ...) stored",
                         ["network"])
INGEST_SECONDS = Histogram(
    "badgetrack_ingest_duration_seconds", "Time of one pipeline ingest (decode, transaction, commit)",
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0),
)
INGEST_BATCH_POINTS = Histogram(
    "badgetrack_ingest_batch_points", "Track points one uplink added to its badge's track (the fusion batch)",
    buckets=(0, 1, 2, 5, 10, 20, 50, 100, 200),
)
GROUP_COMMIT_BATCH_SIZE = Histogram(
    "badgetrack_group_commit_batch_size", "Uplinks and events one group commit stored in one transaction",
    buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
)
FIXES = Counter("badgetrack_fixes_total", "GNSS fixes seen by the filter, used (gate passed) or rejected",
                ["result"])
FILTER_REINITIALISATIONS = Counter(
    "badgetrack_filter_reinitialisations_total",
    "Filter positions restarted on a fix after consecutive rejections (one, against an origin no fix confirmed)",
)
ALERTS = Counter("badgetrack_alerts_total", "Alerts raised, by type", ["type"])
WEBHOOK_DELIVERIES = Counter("badgetrack_webhook_deliveries_total", "Outgoing alert webhook POSTs, by result",
                             ["result"])
DOWNLINKS = Counter("badgetrack_downlinks_total", "Downlinks handed to a network server, by network and result",
                    ["network", "result"])
SUBSCRIPTION_BACKLOG = Gauge(
    "badgetrack_subscription_backlog", "Alerts committed but not yet delivered to enabled subscriptions",
    multiprocess_mode="livemostrecent",
)
LIVE_BADGES = Gauge(
    "badgetrack_live_badges", "Active badges heard within their facility's offline timeout",
    multiprocess_mode="livemostrecent",
)
WEBSOCKET_CLIENTS = Gauge("badgetrack_websocket_clients", "Open live-stream WebSocket connections",
                          multiprocess_mode="livesum")
LIVE_MESSAGES_DROPPED = Counter(
    "badgetrack_live_messages_dropped_total",
    "Live-stream messages dropped (oldest first) because a subscriber's socket did not drain",
)


def record_ingest(network: str, status: str, duration_s: float, points: int) -> None:
    """One committed pipeline ingest (an uplink, or a network event when ``status`` is ``event``)."""
    INGEST_SECONDS.observe(duration_s)
    if status == "event":
        NETWORK_EVENTS.labels(network).inc()
    else:
        UPLINKS.labels(network, status).inc()
        if status == "processed":
            INGEST_BATCH_POINTS.observe(points)


def record_group_commit(size: int) -> None:
    """One group-commit batch (app/pipeline/group_commit.py) of ``size`` messages."""
    GROUP_COMMIT_BATCH_SIZE.observe(size)


def record_fixes(used: int, rejected: int, reinitialised: int) -> None:
    """The fix outcomes of one filter step."""
    if used:
        FIXES.labels("used").inc(used)
    if rejected:
        FIXES.labels("rejected").inc(rejected)
    if reinitialised:
        FILTER_REINITIALISATIONS.inc(reinitialised)


def multiprocess() -> bool:
    return bool(os.environ.get(MULTIPROC_ENV))  # prometheus_client ignores an empty value too


def render() -> bytes:
    """The text exposition of this process, or of every process sharing the multi-process directory."""
    if multiprocess():
        registry = CollectorRegistry()
        MultiProcessCollector(registry)  # type: ignore[no-untyped-call]
        return generate_latest(registry)
    return generate_latest()
