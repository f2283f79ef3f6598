"""The ``badgetrack`` command line and the processes it starts (serve, mqtt, demo, keys)."""
