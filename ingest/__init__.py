"""Network-server adapters and the payload codec: bytes and JSON in, domain records out.

This package does not import ``app``: the HTTP routes and the MQTT loop feeding the pipeline live
there.
"""
