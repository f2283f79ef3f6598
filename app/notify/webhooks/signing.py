"""The signature and headers of a webhook delivery.

``X-Badgetrack-Signature: sha256=<hex>`` where ``<hex>`` is the lowercase hex HMAC-SHA256 of the
raw request body (the exact bytes sent) keyed with the subscription's secret (UTF-8), the
GitHub-style format. Receivers recompute it over the bytes they received, before parsing, and
compare in constant time. ``X-Badgetrack-Alert-Id`` is the idempotency key (delivery is
at-least-once), ``X-Badgetrack-Timestamp`` the Unix time of the attempt (not signed: the alert's
own ``created_at`` in the signed body is what a receiver should use to reject stale replays).
"""

from __future__ import annotations

import hashlib
import hmac
import time

SIGNATURE_HEADER = "X-Badgetrack-Signature"
ALERT_ID_HEADER = "X-Badgetrack-Alert-Id"
SUBSCRIPTION_ID_HEADER = "X-Badgetrack-Subscription-Id"
TIMESTAMP_HEADER = "X-Badgetrack-Timestamp"
SIGNATURE_PREFIX = "sha256="


def signature(secret: str, body: bytes) -> str:
    """``sha256=<hex HMAC-SHA256(secret, body)>``."""
    return SIGNATURE_PREFIX + hmac.new(secret.encode("utf-8"), body, hashlib.sha256).hexdigest()


def verify(secret: str, body: bytes, header: str) -> bool:
    """What a receiver does (also documented in docs/api.md): constant-time comparison."""
    return hmac.compare_digest(signature(secret, body), header)


def delivery_headers(secret: str, body: bytes, *, alert_id: int, subscription_id: int,
                     now_s: float | None = None) -> dict[str, str]:
    return {
        "Content-Type": "application/json",
        SIGNATURE_HEADER: signature(secret, body),
        ALERT_ID_HEADER: str(alert_id),
        SUBSCRIPTION_ID_HEADER: str(subscription_id),
        TIMESTAMP_HEADER: str(int(now_s if now_s is not None else time.time())),
    }
