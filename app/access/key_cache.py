"""API keys remembered in memory for a short time, so that a request does not pay a database
round trip to learn who is calling.

A network server posts every uplink with the same key; without the cache each one costs a key
lookup (and a connection from the pool) before the pipeline even starts. The price is that a
revoked key keeps working in a process that has it cached for at most ``ttl_s`` seconds
(``BADGETRACK_KEY_CACHE_TTL_S``; 0 turns the cache off); a key revoked through the API is
dropped at once from the cache of the process that revoked it. Only keys that resolved are cached: an
unknown token is looked up every time, so a key created a moment ago works at once.

Entries are keyed by the token's sha256 (the stored hash), never by the token itself.
"""

from __future__ import annotations

import threading
import time
from typing import Generic, TypeVar

Value = TypeVar("Value")

_MAX_ENTRIES = 10_000  # far more keys than a deployment has; bounds what random tokens cannot grow


class KeyCache(Generic[Value]):
    """token hash -> value, each entry valid for ``ttl_s`` seconds after it was looked up."""

    def __init__(self, ttl_s: float, *, max_entries: int = _MAX_ENTRIES) -> None:
        if ttl_s < 0:
            raise ValueError("ttl_s must not be negative")
        self._ttl_s = ttl_s
        self._max_entries = max_entries
        self._entries: dict[str, tuple[float, Value]] = {}
        self._lock = threading.Lock()

    @property
    def ttl_s(self) -> float:
        return self._ttl_s

    def get(self, token_hash: str) -> Value | None:
        entry = self._entries.get(token_hash)
        if entry is None:
            return None
        expires_at, value = entry
        if time.monotonic() >= expires_at:
            with self._lock:
                if self._entries.get(token_hash) is entry:
                    del self._entries[token_hash]
            return None
        return value

    def put(self, token_hash: str, value: Value) -> None:
        if self._ttl_s <= 0:
            return
        now = time.monotonic()
        with self._lock:
            if len(self._entries) >= self._max_entries:
                self._entries = {k: e for k, e in self._entries.items() if e[0] > now}
                if len(self._entries) >= self._max_entries:
                    self._entries.clear()
            self._entries[token_hash] = (now + self._ttl_s, value)

    def forget(self, token_hash: str) -> None:
        """Drop one key (revoked through this process: no reason to wait for its TTL)."""
        with self._lock:
            self._entries.pop(token_hash, None)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
