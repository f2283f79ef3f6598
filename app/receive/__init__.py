"""Network server to badgetrack: the webhook routes and the MQTT ingest service, both feeding the
pipeline."""
