"""Which The Things Stack push URLs the server may POST downlinks to: the downlink SSRF guard.

A push URL arrives in a webhook header (``X-Downlink-Push``), so whoever holds an ingest key
chooses it, and the server later POSTs there by itself (GNSS on demand, alert downlinks, admin
downlinks). Without a policy an ingest key could make the server a client of any internal URL.
A push URL is followed only when

* it is ``http``/``https``, without credentials, of the TTS push-endpoint shape
  (``/api/v3/as/applications/{app}/webhooks/{id}/devices/{dev}/down/push|replace``);
* its host is one of ``BADGETRACK_TTS_HOSTS`` (the deployment's clusters) when that is set;
* its address passes the webhook subscriptions' rules (:class:`UrlPolicy`: public addresses, or
  ``BADGETRACK_WEBHOOK_ALLOW_NETWORKS`` for an on-premises stack): an IP literal or ``localhost``
  is judged when the URL is stored, every host again when the connection is opened (the guarded
  transport of :mod:`app.notify.webhooks.urlpolicy`, so DNS rebinding cannot slip through).

The check runs when the URL is stored (a refused one is not kept: the badge keeps its previous
route) and again before every send (a URL stored under an earlier policy is not followed).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from urllib.parse import urlsplit

from app.notify.webhooks.urlpolicy import UrlPolicy, parse_networks
from app.settings import Settings

# The Things Stack's webhook downlink queue.
TTS_PUSH_PATH = re.compile(r"/api/v3/as/applications/[^/]+/webhooks/[^/]+/devices/[^/]+/down/(push|replace)")


class RefusedPushUrl(ValueError):
    """A push URL the policy does not follow; ``str()`` says why, without the URL's secrets."""


@dataclass(frozen=True, slots=True)
class PushPolicy:
    """The hosts of the configured clusters (empty: any) and the address rules of webhooks."""

    tts_hosts: frozenset[str] = frozenset()
    addresses: UrlPolicy = UrlPolicy()

    @classmethod
    def from_settings(cls, settings: Settings) -> PushPolicy:
        return cls(frozenset(settings.tts_hosts), UrlPolicy(parse_networks(settings.webhook_allow_networks)))

    def check_shape(self, url: str) -> str:
        """``url`` if its scheme, credentials, path and host name may be followed, else
        :class:`RefusedPushUrl`.

        What needs no address: before every send (addresses are then judged at connection time)."""
        try:
            parts = urlsplit(url)
            parts.port  # noqa: B018 - raises ValueError on a bad port
        except ValueError:
            raise RefusedPushUrl("push URL is not a valid URL") from None
        if parts.scheme not in ("http", "https"):
            raise RefusedPushUrl("push URL is not http(s)")
        if parts.username is not None or parts.password is not None:
            raise RefusedPushUrl("push URL carries credentials (the API key is the bearer token)")
        if not TTS_PUSH_PATH.fullmatch(parts.path):
            raise RefusedPushUrl("push URL is not a The Things Stack push endpoint")
        host = (parts.hostname or "").rstrip(".")
        if self.tts_hosts and host not in self.tts_hosts:
            raise RefusedPushUrl(f"push URL host {host} is not a configured cluster (BADGETRACK_TTS_HOSTS)")
        return url

    def check(self, url: str) -> str:
        """The whole check at storage time: shape, host list, and the address rules that need no DNS."""
        self.check_shape(url)
        try:
            self.addresses.check_url(url)
        except ValueError as error:
            raise RefusedPushUrl(f"push {error}") from None
        return url
