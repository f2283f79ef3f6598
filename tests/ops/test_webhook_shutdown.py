"""The alert webhook worker's part of a graceful shutdown: a delivery in progress ends after its
current POST with its cursor recorded and its lease released, so that another process (or the
next start) delivers the rest at once, each alert once."""

from __future__ import annotations

import time

from tests.api.test_webhooks import Hooks, create, hooks, receiver, wait_for
from tests.http_recorder import Recorder

__all__ = ["hooks", "receiver"]  # the fixtures of the webhook tests
DELAY_S = 0.5
ALERTS = 6


def test_stop_ends_a_delivery_after_its_current_post_and_releases_the_lease(hooks: Hooks,
                                                                            receiver: Recorder) -> None:
    receiver.delay_s = DELAY_S
    with hooks.client("admin_a") as client:
        subscription = create(client, receiver.url("/slow"))
    ids = [hooks.insert_alert("panic") for _ in range(ALERTS)]
    wait_for(lambda: len(receiver.on("/slow")) >= 1)
    started = time.monotonic()
    hooks.app.state.webhook_worker.stop()
    stop_s = time.monotonic() - started
    row = hooks.subscription_row(subscription["id"])
    delivered = [request.json()["id"] for request in receiver.on("/slow")]
    assert row.leased_until is None  # released: the next worker need not wait for it to expire
    assert row.cursor == delivered[-1] and len(delivered) < ALERTS
    assert stop_s < 2 * DELAY_S + 0.5  # the POST in flight, not the whole batch
    receiver.delay_s = 0.0
    hooks.app.state.webhook_worker.start()  # as the next process would
    wait_for(lambda: len(receiver.on("/slow")) == ALERTS)
    time.sleep(0.3)
    assert [request.json()["id"] for request in receiver.on("/slow")] == ids  # each once, in order
    with hooks.client("admin_a") as client:
        assert client.delete(f"/api/v1/subscriptions/{subscription['id']}").status_code == 204
