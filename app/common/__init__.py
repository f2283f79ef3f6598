"""Shared by every layer of the service: time on the wire (UTC, RFC 3339) and periodic background jobs."""
