"""The alerts core: geofences (geometry), the alert engine of the ingest pipeline, the offline
checker, and what happens after commit (live stream, downlinks to the wearer)."""
