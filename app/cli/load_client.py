"""The HTTP client of ``badgetrack simulate``: one keep-alive HTTP/1.1 connection per lane, on
asyncio streams (TLS for ``https``).

Why not httpx, which the rest of the code uses: a load generator's own cost per request must
stay far below the server's, on the same machine too. httpx cost 1.5 ms of CPU per request on
one connection here and 11 ms on a pool of 64 (its pool does work per pooled connection and per
queued request on every request), so at 10,000 badges the client, not the deployment, was the
limit. This does only what a webhook POST needs: a request written in one piece, the status
line, ``Content-Length`` or chunked bodies, ``Connection: close``, and one retry on a fresh
connection when a reused one turns out to have been closed by the server before answering (what
every keep-alive client does; an ingest is idempotent anyway).
"""

from __future__ import annotations

import asyncio
import ssl
from dataclasses import dataclass
from urllib.parse import urlsplit


class LoadClientError(Exception):
    """A request that got no HTTP answer; the subclass names why (the tally counts by name)."""


class ConnectError(LoadClientError):
    pass


class ReadTimeout(LoadClientError):
    pass


class ProtocolError(LoadClientError):
    pass


@dataclass(frozen=True, slots=True)
class Target:
    """Where the requests go: scheme, host, port and the base path of ``--url``."""

    host: str
    port: int
    tls: bool
    base_path: str

    @classmethod
    def parse(cls, url: str) -> Target:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"--url must be http://host[:port][/path] or https://..., not {url!r}")
        tls = parts.scheme == "https"
        return cls(parts.hostname, parts.port or (443 if tls else 80), tls, parts.path.rstrip("/"))

    @property
    def host_header(self) -> str:
        default = 443 if self.tls else 80
        return self.host if self.port == default else f"{self.host}:{self.port}"


class Connection:
    """One connection, one request at a time (the caller serialises: simulate's pool)."""

    def __init__(self, target: Target, headers: dict[str, str], timeout_s: float) -> None:
        self._target = target
        self._timeout_s = timeout_s
        fixed = {"Host": target.host_header, **headers}
        self._head_fields = "".join(f"{name}: {value}\r\n" for name, value in fixed.items())
        self._ssl = ssl.create_default_context() if target.tls else None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def post(self, path: str, body: bytes) -> tuple[int, bytes]:
        """(status, body) of ``POST <base path><path>``."""
        request = (f"POST {self._target.base_path}{path} HTTP/1.1\r\n{self._head_fields}"
                   f"Content-Length: {len(body)}\r\n\r\n").encode("latin-1") + body
        reused = self._writer is not None
        try:
            return await self._exchange(request)
        except (ConnectionError, asyncio.IncompleteReadError) as error:
            self.close()
            if not reused or (isinstance(error, asyncio.IncompleteReadError) and error.partial):
                raise ProtocolError(f"connection lost: {error!r}") from None
        try:  # the server had closed the idle connection: once more on a new one
            return await self._exchange(request)
        except (ConnectionError, asyncio.IncompleteReadError) as error:
            self.close()
            raise ProtocolError(f"connection lost: {error!r}") from None

    async def _exchange(self, request: bytes) -> tuple[int, bytes]:
        if self._writer is None:
            try:
                self._reader, self._writer = await asyncio.wait_for(
                    asyncio.open_connection(self._target.host, self._target.port, ssl=self._ssl,
                                            server_hostname=self._target.host if self._ssl else None),
                    self._timeout_s)
            except (OSError, TimeoutError) as error:
                raise ConnectError(f"{self._target.host}:{self._target.port}: {error!r}") from None
        assert self._reader is not None and self._writer is not None
        self._writer.write(request)
        try:
            return await asyncio.wait_for(self._response(self._reader), self._timeout_s)
        except TimeoutError:
            self.close()
            raise ReadTimeout(f"no answer within {self._timeout_s:g} s") from None

    async def _response(self, reader: asyncio.StreamReader) -> tuple[int, bytes]:
        head = await reader.readuntil(b"\r\n\r\n")
        status_line, *lines = head[:-4].decode("latin-1").split("\r\n")
        try:
            status = int(status_line.split(" ", 2)[1])
        except (IndexError, ValueError):
            self.close()
            raise ProtocolError(f"not an HTTP status line: {status_line[:80]!r}") from None
        fields: dict[str, str] = {}
        for line in lines:
            name, _, value = line.partition(":")
            fields[name.strip().lower()] = value.strip()
        if fields.get("transfer-encoding", "").lower() == "chunked":
            body = await self._chunked(reader)
        else:
            body = await reader.readexactly(int(fields.get("content-length", "0")))
        if fields.get("connection", "").lower() == "close":
            self.close()
        return status, body

    @staticmethod
    async def _chunked(reader: asyncio.StreamReader) -> bytes:
        parts: list[bytes] = []
        while True:
            size = int((await reader.readuntil(b"\r\n")).split(b";", 1)[0].strip(), 16)
            if size == 0:
                while (await reader.readuntil(b"\r\n")) != b"\r\n":  # trailers
                    pass
                return b"".join(parts)
            parts.append(await reader.readexactly(size))
            await reader.readexactly(2)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None
