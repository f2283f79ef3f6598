"""After commit: the live hub, alert dispatch, downlinks to badges, the MQTT client and outgoing
webhooks."""
