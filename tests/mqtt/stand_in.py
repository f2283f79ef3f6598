"""A stand-in for The Things Stack's downlink push endpoint: a real HTTP server on loopback.

It is an external system's stand-in (not a mock of ours): it answers like TTS does (200 with an
empty JSON object, or the status it is told to answer) and records every request it gets.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class RecordedRequest:
    method: str
    path: str
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


@dataclass
class StandIn:
    base_url: str
    requests: list[RecordedRequest] = field(default_factory=list)
    answer_status: int = 200


@contextmanager
def tts_push_endpoint() -> Iterator[StandIn]:
    state: dict[str, StandIn] = {}

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 - http.server's naming
            length = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(length)
            stand_in = state["stand_in"]
            stand_in.requests.append(
                RecordedRequest("POST", self.path, {k.lower(): v for k, v in self.headers.items()}, body)
            )
            answer = b"{}" if stand_in.answer_status < 300 else b'{"code": 7, "message": "no rights"}'
            self.send_response(stand_in.answer_status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(answer)))
            self.end_headers()
            self.wfile.write(answer)

        def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - keep tests quiet
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    state["stand_in"] = StandIn(base_url=f"http://127.0.0.1:{server.server_address[1]}")
    thread = threading.Thread(target=server.serve_forever, name="tts-stand-in", daemon=True)
    thread.start()
    try:
        yield state["stand_in"]
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
