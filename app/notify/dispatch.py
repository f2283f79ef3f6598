"""What happens after an ingest's transaction committed: the live stream and the badge.

All best effort, never failing, slowing down or undoing an ingest (the alert row is committed;
the REST API and the webhook subscriptions read it from there):

* every alert is published on the live hub as ``{"type": "alert", ...}`` (non-blocking);
* an alarming geofence transition alerts the wearer with protocol command 0x04 (code 1: entered
  a restricted zone, 2: left the permitted area) through the badge's downlink route;
* a GNSS request of the ingest is sent as command 0x02 the same way, and a GNSS interval of the
  interval policy (``app.pipeline.gnss_interval``) as command 0x01.

Sending can wait on a network server for seconds, so it runs on a small worker pool, never on
the webhook's request; a badge without a route, or a refused downlink, is logged.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.records import RaisedAlert, live_body
from app.common import metrics
from app.db.models import Badge
from app.notify.downlinks import DownlinkError, DownlinkRoute, DownlinkSender, NoDownlinkRoute
from app.notify.live import LiveHub
from ingest.codec import Alert, Command, FixNow, GnssInterval, command_to_json, encode_downlink

log = logging.getLogger(__name__)


_ROUTE = select(Badge.dev_eui, Badge.network, Badge.application_id, Badge.downlink_push_url,
                Badge.downlink_api_key, Badge.downlink_mqtt_topic)


class AlertDispatcher:
    """One per process, sending through the process's DownlinkSender."""

    def __init__(self, live: LiveHub, session_factory: sessionmaker[Session], sender: DownlinkSender,
                 *, downlinks: bool = True, workers: int = 2) -> None:
        self._live = live
        self._session_factory = session_factory
        self._sender = sender
        self._downlinks = downlinks
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="alert-downlink")
        self.downlinks_sent = 0
        self.downlinks_failed = 0

    def publish_outcome(self, outcome: Any) -> None:
        """An ingest outcome's position message, its alerts and its GNSS request."""
        self._live.publish_outcome(outcome)
        self.dispatch(getattr(outcome, "alerts", ()))
        if getattr(outcome, "fix_requested", False) and outcome.badge_id is not None:
            self._submit(outcome.badge_id, FixNow(), {"dev_eui": outcome.dev_eui, "why": "gnss_on_demand"})
        interval_s = getattr(outcome, "gnss_interval_s", None)
        if interval_s is not None and outcome.badge_id is not None:
            self._submit(outcome.badge_id, GnssInterval(interval_s),
                         {"dev_eui": outcome.dev_eui, "why": "gnss_interval"})

    def dispatch(self, alerts: Iterable[RaisedAlert]) -> None:
        for raised in alerts:
            alert = raised.alert
            metrics.ALERTS.labels(alert.type).inc()
            self._live.publish_alert(alert.facility_id, alert.badge, live_body(alert))
            if raised.downlink_code is not None and self._downlinks:
                self._submit(raised.badge_id, Alert(raised.downlink_code),
                             {"dev_eui": alert.badge, "alert_id": alert.id})

    def _submit(self, badge_id: int, command: Command, context: dict[str, Any]) -> None:
        try:
            self._executor.submit(self._send, badge_id, command, context)
        except RuntimeError:  # shutting down
            log.warning("downlink not sent: shutting down", extra={**context, **command_to_json(command)})

    def _send(self, badge_id: int, command: Command, context: dict[str, Any]) -> None:
        extra = {**context, **command_to_json(command)}
        try:
            with self._session_factory() as session:
                # The route's columns only (Core): loading the ORM object cost more than the rest
                # of a first-seen badge's ingest, and every first uplink sends its GNSS schedule.
                badge = session.execute(_ROUTE.where(Badge.id == badge_id)).first()
                if badge is None:
                    return
                route = DownlinkRoute.from_badge(badge)
            self._sender.send(route, encode_downlink([command]), context=extra)
            self.downlinks_sent += 1
        except NoDownlinkRoute as exc:
            self.downlinks_failed += 1
            log.info("downlink not sent: no route", extra={**extra, "reason": str(exc)})
        except DownlinkError as exc:
            self.downlinks_failed += 1
            log.warning("downlink failed", extra={**extra, "reason": str(exc)})
        except Exception:  # noqa: BLE001 - a worker must not die silently
            self.downlinks_failed += 1
            log.exception("downlink failed unexpectedly", extra=extra)

    def close(self) -> None:
        """Wait for the downlinks in flight (each bounded by the sender's timeout)."""
        self._executor.shutdown(wait=True, cancel_futures=True)
