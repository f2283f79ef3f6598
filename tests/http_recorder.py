"""A real HTTP server on loopback that records what it is sent: the stand-in for the external
systems badgetrack calls (The Things Stack's downlink push endpoint, alert webhook receivers).

Not a mock of ours: it speaks HTTP on a real socket, records every POST (path, lower-cased
headers, body) and answers the status it is told to: ``statuses[path]`` in turn (the last one
repeats), else ``answer_status``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class RecordedRequest:
    method: str
    path: str
    headers: dict[str, str]  # names lower-cased
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


@dataclass
class Recorder:
    base_url: str
    error_body: bytes  # answered with every status >= 300 (2xx answer "{}")
    requests: list[RecordedRequest] = field(default_factory=list)
    answer_status: int = 200
    delay_s: float = 0.0  # before answering (a slow receiver)
    statuses: dict[str, list[int]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def port(self) -> int:
        return int(self.base_url.rsplit(":", 1)[1])

    def url(self, path: str) -> str:
        return f"{self.base_url}{path}"

    def on(self, path: str) -> list[RecordedRequest]:
        with self.lock:
            return [request for request in self.requests if request.path == path]

    def _record(self, request: RecordedRequest) -> int:
        with self.lock:
            self.requests.append(request)
            codes = self.statuses.get(request.path)
            if not codes:
                return self.answer_status
            return codes.pop(0) if len(codes) > 1 else codes[0]


@contextmanager
def recording_server(error_body: bytes = b'{"code": 7, "message": "no rights"}') -> Iterator[Recorder]:
    """Serve on 127.0.0.1 (a free port) until the block ends."""
    holder: dict[str, Recorder] = {}

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 - http.server's naming
            body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
            recorder = holder["recorder"]
            status = recorder._record(
                RecordedRequest("POST", self.path, {k.lower(): v for k, v in self.headers.items()}, body)
            )
            answer = b"{}" if status < 300 else recorder.error_body
            time.sleep(recorder.delay_s)
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(answer)))
            self.end_headers()
            self.wfile.write(answer)

        def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - keep tests quiet
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    holder["recorder"] = Recorder(base_url=f"http://127.0.0.1:{server.server_address[1]}", error_body=error_body)
    thread = threading.Thread(target=server.serve_forever, name="http-recorder", daemon=True)
    thread.start()
    try:
        yield holder["recorder"]
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
