"""Which webhook URLs the server may POST to: the SSRF guard.

Webhook URLs are chosen by facility admins and fetched by the server, from inside the
deployment's network. Without a guard an admin could make the server POST to its own metadata
service (169.254.169.254), to the database host, or to anything on the private network. So:

* the URL must be ``http``/``https`` with a host, no credentials, bounded length (checked at
  creation: 422);
* an IP-literal host, or ``localhost``, outside the allow-list is refused at creation (422), and
  so is a host the HTTP client cannot encode (non-ASCII digits, invalid IDNA) or an IPv4 address
  in a legacy notation the resolver would accept (octal ``0177.0.0.1``, ``127.1``, an integer);
* every connection the delivery client opens resolves the host itself and refuses when ANY
  address it resolves to is not globally routable (loopback, private, link-local, CGNAT,
  multicast, reserved, unspecified; an IPv6 address that reaches an IPv4 one, IPv4-mapped,
  6to4 (2002::/16) or NAT64 (64:ff9b::/96, 64:ff9b:1::/48), is judged as that IPv4 address), unless the
  address lies in ``BADGETRACK_WEBHOOK_ALLOW_NETWORKS``. It then connects to exactly the address
  it checked, so a DNS answer that changes between check and connect (rebinding) cannot slip
  through. Redirects are never followed, and proxies from the environment are ignored.

The allow-list exists for deployments whose receivers live on a private network (and for the
tests, whose receiver is on loopback).
"""

from __future__ import annotations

import ipaddress
import socket
import typing
from collections.abc import Iterable
from dataclasses import dataclass
from urllib.parse import urlsplit

import httpcore
import httpx

IpNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network
IpAddress = ipaddress.IPv4Address | ipaddress.IPv6Address

MAX_URL_LENGTH = 2048


class RefusedAddress(httpx.ConnectError):
    """The webhook host resolved to an address the policy refuses (never sent)."""


def parse_networks(values: Iterable[str]) -> tuple[IpNetwork, ...]:
    """CIDRs (``10.0.0.0/8``, ``127.0.0.1``, ``::1/128``) -> networks; ValueError on a bad one."""
    return tuple(ipaddress.ip_network(value.strip(), strict=False) for value in values if value.strip())


# IPv6 prefixes whose last 32 bits are an IPv4 address the packet is translated to: NAT64's
# well-known prefix (RFC 6052) and its local-use prefix (RFC 8215).
_NAT64_PREFIXES = (ipaddress.IPv6Network("64:ff9b::/96"), ipaddress.IPv6Network("64:ff9b:1::/48"))


def _normalised(address: IpAddress) -> IpAddress:
    """The IPv4 address an IPv6 address reaches (mapped, 6to4, NAT64), else the address itself."""
    if not isinstance(address, ipaddress.IPv6Address):
        return address
    if address.ipv4_mapped is not None:
        return address.ipv4_mapped
    if address.sixtofour is not None:  # 2002:AABB:CCDD::/48 routes to AA.BB.CC.DD (RFC 3056)
        return address.sixtofour
    if any(address in prefix for prefix in _NAT64_PREFIXES):
        return ipaddress.IPv4Address(int(address) & 0xFFFF_FFFF)
    return address


def _legacy_ipv4(host: str) -> bool:
    """A host the C resolver reads as IPv4 although it is not dotted-decimal: octal (0177.0.0.1),
    hexadecimal (0x7f.1), shortened (127.1) or a bare integer (2130706433), inet_aton(3)."""
    try:
        ipaddress.IPv4Address(host)
        return False
    except ValueError:
        pass
    try:
        socket.inet_aton(host)
    except OSError:
        return False
    return True


def _client_host(url: str) -> str:
    """The host the delivery client (httpx) will connect to, ASCII (IDNA-encoded), or ValueError."""
    try:
        return httpx.URL(url).raw_host.decode("ascii")
    except (httpx.InvalidURL, UnicodeError) as error:
        raise ValueError(f"url host is not valid: {error}") from None


@dataclass(frozen=True, slots=True)
class UrlPolicy:
    """The allow-list of non-public networks webhooks may reach (empty: public addresses only)."""

    allow: tuple[IpNetwork, ...] = ()

    def address_allowed(self, address: IpAddress) -> bool:
        reached = _normalised(address)
        if any(candidate in network for network in self.allow for candidate in (address, reached)):
            return True
        return reached.is_global and not reached.is_multicast and not reached.is_reserved

    def check_url(self, url: str) -> str:
        """The URL, normalised (surrounding blanks removed), or ValueError with the reason.

        Only what can be decided without DNS: hostnames are checked at connection time.
        """
        url = url.strip()
        if len(url) > MAX_URL_LENGTH:
            raise ValueError(f"url longer than {MAX_URL_LENGTH} characters")
        if any(ord(char) < 0x21 or ord(char) == 0x7F for char in url):
            raise ValueError("url must not contain spaces or control characters")
        try:
            parts = urlsplit(url)
            port = parts.port
        except ValueError as error:
            raise ValueError(f"url is not a valid URL: {error}") from None
        if parts.scheme not in ("http", "https"):
            raise ValueError("url must be http:// or https://")
        host = parts.hostname
        if not host:
            raise ValueError("url has no host")
        if parts.username is not None or parts.password is not None:
            raise ValueError("url must not carry credentials (the signature authenticates deliveries)")
        if port == 0:
            raise ValueError("url port must be 1-65535")
        if _legacy_ipv4(host):
            raise ValueError(f"url host {host} is an IPv4 address not written in dotted-decimal; write it as a.b.c.d")
        host = _client_host(url).strip("[]")
        try:
            literal: IpAddress | None = ipaddress.ip_address(host)
        except ValueError:
            literal = None
        if literal is not None and not self.address_allowed(literal):
            raise ValueError(
                f"url host {host} is not a public address (private, loopback, link-local, ...); "
                "allow its network in BADGETRACK_WEBHOOK_ALLOW_NETWORKS to permit it"
            )
        if literal is None and (host == "localhost" or host.endswith(".localhost")):
            if not self.address_allowed(ipaddress.ip_address("127.0.0.1")):
                raise ValueError("url host localhost is a loopback address; allow 127.0.0.0/8 to permit it")
        return url


class _GuardedBackend(httpcore.SyncBackend):
    """Resolves the host itself, refuses disallowed addresses, connects to the checked address."""

    def __init__(self, policy: UrlPolicy) -> None:
        self._policy = policy

    def connect_tcp(
        self,
        host: str,
        port: int,
        timeout: float | None = None,
        local_address: str | None = None,
        socket_options: typing.Iterable[httpcore.SOCKET_OPTION] | None = None,
    ) -> httpcore.NetworkStream:
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as error:
            raise httpcore.ConnectError(f"cannot resolve {host}: {error}") from error
        # An AF_INET/AF_INET6 sockaddr's first item is the address string (typeshed's union also
        # covers other families, whose first item may be an int).
        addresses = [ipaddress.ip_address(typing.cast(str, info[4][0]).split("%")[0]) for info in infos]
        refused = [str(address) for address in addresses if not self._policy.address_allowed(address)]
        if refused or not addresses:
            raise RefusedAddress(
                f"{host} resolves to a non-public address ({', '.join(refused) or 'none'}); "
                "refused (BADGETRACK_WEBHOOK_ALLOW_NETWORKS)"
            )
        last: Exception | None = None
        for address in addresses:
            try:
                return super().connect_tcp(str(address), port, timeout, local_address, socket_options)
            except httpcore.ConnectError as error:
                last = error
        assert last is not None
        raise last


class GuardedTransport(httpx.HTTPTransport):
    """An httpx transport whose connections go through :class:`_GuardedBackend`.

    httpx does not expose httpcore's ``network_backend``; the pool is rebuilt with it (the same
    options httpx would use, minus proxies). ``tests/api/test_webhooks.py`` refuses a loopback
    receiver through this path, so an httpx change that bypassed it would fail there.
    """

    def __init__(self, policy: UrlPolicy) -> None:
        super().__init__(trust_env=False)
        ssl_context = httpx.create_ssl_context(trust_env=False)
        self._pool = httpcore.ConnectionPool(
            ssl_context=ssl_context, max_connections=20, max_keepalive_connections=10,
            keepalive_expiry=5.0, network_backend=_GuardedBackend(policy),
        )


def guarded_client(policy: UrlPolicy, timeout_s: float) -> httpx.Client:
    """The delivery client: guarded connections, bounded timeouts, no redirects, no env proxies."""
    return httpx.Client(
        transport=GuardedTransport(policy),
        timeout=httpx.Timeout(timeout_s, connect=min(timeout_s, 5.0)),
        follow_redirects=False,
        trust_env=False,
        headers={"User-Agent": "badgetrack-webhook/1"},
    )
