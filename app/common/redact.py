"""Secrets out of log lines: API tokens in query strings and ``Authorization`` values.

Browsers put the live stream's token in ``?token=`` (they cannot set WebSocket headers), and
uvicorn logs every request line and WebSocket handshake with its query string, so a filter on
the one log handler rewrites each record's rendered message before any formatter sees it. The
token is replaced, the rest of the line (path, status, other parameters) kept for debugging.
"""

from __future__ import annotations

import logging
import re

REDACTED = "[redacted]"

# token=..., access_token=..., api_key=... in a query string (or anywhere a URL is quoted), and
# "Bearer <token>" wherever a header value ends up in a message.
_QUERY_SECRET = re.compile(r"(?i)(\b(?:token|access_token|api_key|apikey)=)[^&\s\"']+")
_BEARER = re.compile(r"(?i)(\bbearer\s+)[^\s\"',]+")


def redact(text: str) -> str:
    """``text`` with every token value replaced by ``[redacted]``."""
    return _BEARER.sub(rf"\g<1>{REDACTED}", _QUERY_SECRET.sub(rf"\g<1>{REDACTED}", text))


class RedactingFilter(logging.Filter):
    """Rewrites a record's message (its arguments merged in) and string ``extra`` fields."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        cleaned = redact(message)
        if cleaned != message:
            record.msg, record.args = cleaned, None
        for key, value in list(vars(record).items()):
            if key not in ("msg", "args") and isinstance(value, str) and key not in _PLAIN_ATTRS:
                setattr(record, key, redact(value))
        return True


# LogRecord attributes that never hold request data (names, paths of our own source files).
_PLAIN_ATTRS = frozenset({"name", "levelname", "pathname", "filename", "module", "funcName", "threadName",
                          "processName", "taskName"})
