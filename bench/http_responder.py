"""A minimal HTTP/1.1 responder on loopback: the load client's own ceiling.

Every request (keep-alive, any method, a ``Content-Length`` body) is answered ``200 {}`` without
parsing anything else: no framework, no authentication, the event loop of libuv (uvloop) where
installed. What ``wrk`` reaches against it is what the client can send on this machine at all,
so a server figure far below it is the server's, not the client's (bench/ingest_ceiling.py prints
it as the "client ceiling" row).

Usage: ``python bench/http_responder.py PORT`` (serves until SIGTERM / SIGINT).
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from typing import Any

_ANSWER = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 2\r\n\r\n{}"


class _Responder(asyncio.Protocol):
    def __init__(self) -> None:
        self._buffer = b""
        self._transport: Any = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport  # asyncio's or uvloop's (not an asyncio.Transport subclass)

    def data_received(self, data: bytes) -> None:
        buffer = self._buffer + data
        answers = 0
        while True:
            head_end = buffer.find(b"\r\n\r\n")
            if head_end < 0:
                break
            length = 0
            for line in buffer[:head_end].split(b"\r\n")[1:]:
                name, _, value = line.partition(b":")
                if name.strip().lower() == b"content-length":
                    length = int(value)
            end = head_end + 4 + length
            if len(buffer) < end:
                break
            buffer = buffer[end:]
            answers += 1
        self._buffer = buffer
        if answers and self._transport is not None:
            self._transport.write(_ANSWER * answers)


async def _serve(port: int) -> None:
    loop = asyncio.get_running_loop()
    server = await loop.create_server(_Responder, "127.0.0.1", port, backlog=1024)
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    async with server:
        await stop.wait()


def main() -> None:
    port = int(sys.argv[1])
    with contextlib.suppress(ImportError):
        import uvloop

        uvloop.run(_serve(port))
        return
    asyncio.run(_serve(port))


if __name__ == "__main__":
    main()
