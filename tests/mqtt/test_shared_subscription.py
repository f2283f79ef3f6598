"""MQTT v5 shared subscriptions (``BADGETRACK_MQTT_SHARE_GROUP``): the topic filters. That two
``badgetrack mqtt`` processes sharing one subscription (beside ``serve --workers 2``) store the
same tracks as one process is tests/ops/test_scale_out.py, on the real Mosquitto and PostgreSQL."""

from __future__ import annotations

import pytest

from ingest.mqtt_topics import shared_subscription


def test_a_share_group_prefixes_every_filter() -> None:
    assert shared_subscription("v3/+/devices/+/#", "badgetrack") == "$share/badgetrack/v3/+/devices/+/#"
    assert shared_subscription("application/+/device/+/event/+", None) == "application/+/device/+/event/+"
    for bad in ("a/b", "a+", "#", "$x"):
        with pytest.raises(ValueError):
            shared_subscription("x/#", bad)
