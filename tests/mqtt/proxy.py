"""A loopback TCP proxy in front of a server (the broker, PostgreSQL), to cut, stall and restore
the connection at will without touching the server itself (other tests share it)."""

from __future__ import annotations

import socket
import threading
import time


class TcpProxy:
    """Forwards 127.0.0.1:<port> to ``target``; ``start()``/``cut()`` open and sever the link,
    ``stall()``/``resume()`` stop and restart the flow of bytes on every connection, new ones
    included (as a server stopped by SIGSTOP: connections are accepted, nothing is answered);
    ``slow(delay_s)`` delays every answer of the server by that much (a database that answers
    slowly, but answers).

    The port is reserved up front so that a client can be pointed at it before it listens.
    """

    def __init__(self, target: tuple[str, int]) -> None:
        self._target = target
        probe = socket.socket()
        probe.bind(("127.0.0.1", 0))
        self.port = int(probe.getsockname()[1])
        probe.close()
        self._listener: socket.socket | None = None
        self._sockets: list[socket.socket] = []
        self._lock = threading.Lock()
        self._flowing = threading.Event()
        self._flowing.set()
        self._answer_delay_s = 0.0
        self.connections = 0

    def start(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(8)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self._target)
            with self._lock:
                self._sockets += [client, upstream]
                self.connections += 1
            for source, sink, answers in ((client, upstream, False), (upstream, client, True)):
                threading.Thread(target=self._pump, args=(source, sink, answers), daemon=True).start()

    def stall(self) -> None:
        self._flowing.clear()

    def resume(self) -> None:
        self._flowing.set()

    def slow(self, answer_delay_s: float) -> None:
        self._answer_delay_s = answer_delay_s

    def _pump(self, source: socket.socket, sink: socket.socket, answers: bool) -> None:
        try:
            while data := source.recv(65536):
                arrived_s = time.monotonic()
                self._flowing.wait()
                if answers and self._answer_delay_s > 0:  # a latency: the pieces of one answer arrive together
                    time.sleep(max(0.0, arrived_s + self._answer_delay_s - time.monotonic()))
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (source, sink):
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def cut(self) -> None:
        """Stop listening and sever every forwarded connection (the broker 'goes away')."""
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)  # wakes the accept() thread (Linux)
            except OSError:
                pass
            self._listener.close()
            self._listener = None
        with self._lock:
            sockets, self._sockets = self._sockets, []
        for sock in sockets:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
        self._flowing.set()  # a stalled pump wakes up to find its sockets closed
