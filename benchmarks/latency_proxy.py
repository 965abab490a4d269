"""A TCP proxy on loopback that delays every HTTP request by a set latency and counts what it carries.

Put in front of a local S3 server (SeaweedFS) it makes a loopback endpoint behave like a remote object
store: each request waits ``delay_s`` before it is forwarded (the round trip of S3, 10-50 ms), while
bandwidth stays the loopback's. A new request is recognised as client bytes arriving after the server
has answered on that connection (HTTP/1.1 keep-alive without pipelining, as boto3 and Arrow's S3
client speak it). It counts requests and the bytes sent back to clients (headers included), so a
benchmark reads "bytes read from S3" off it. Used by ``benchmarks/train_data.py``.
"""

from __future__ import annotations

import re
import socket
import socketserver
import threading
import time
from collections import Counter
from urllib.parse import parse_qs, urlsplit

_CHUNK = 1 << 16
_REQUEST_LINE = re.compile(rb"^([A-Z]+) (\S+) HTTP/1\.[01]\r\n")
KINDS = ("LIST", "GET", "HEAD", "PUT", "DELETE", "OTHER")


def request_kind(method: str, target: str) -> str:
    """The S3 kind of a path-style request: ``LIST`` (a GET of the bucket itself, ListObjects), ``GET``,
    ``HEAD``, ``PUT`` (PutObject and the multipart calls, also POST), ``DELETE`` (DeleteObject, and
    DeleteObjects: POST ``?delete``), else ``OTHER``."""
    parts = urlsplit(target)
    query = parse_qs(parts.query, keep_blank_values=True)
    is_bucket = len([p for p in parts.path.split("/") if p]) <= 1
    if method == "GET":
        return "LIST" if is_bucket and ("list-type" in query or "prefix" in query or not query) else "GET"
    if method == "POST":
        return "DELETE" if "delete" in query else "PUT"
    return method if method in KINDS else "OTHER"


class LatencyProxy:
    """``with LatencyProxy(upstream_host, upstream_port, delay_s) as proxy:`` -> ``proxy.url``;
    ``delay_s`` may be changed while it runs; ``requests``, ``kinds`` (a Counter by :func:`request_kind`)
    and ``bytes_out`` count since :meth:`reset`."""

    def __init__(self, upstream_host: str, upstream_port: int, delay_s: float = 0.0, host: str = "127.0.0.1"):
        self.upstream = (upstream_host, upstream_port)
        self.delay_s = delay_s
        self.requests = 0
        self.kinds: Counter = Counter()
        self.bytes_out = 0
        self._lock = threading.Lock()
        proxy = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self):
                proxy._serve(self.request)

        self._server = socketserver.ThreadingTCPServer((host, 0), Handler)
        self._server.daemon_threads = True
        self.url = f"http://{host}:{self._server.server_address[1]}"
        self._thread = threading.Thread(target=self._server.serve_forever, name="latency-proxy", daemon=True)

    def __enter__(self) -> LatencyProxy:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()

    def reset(self) -> None:
        with self._lock:
            self.requests = self.bytes_out = 0
            self.kinds = Counter()

    def snapshot(self) -> dict:
        """``{"requests": n, "bytes_out": n, "kinds": {kind: n}}`` counted since :meth:`reset`."""
        with self._lock:
            return {"requests": self.requests, "bytes_out": self.bytes_out, "kinds": dict(self.kinds)}

    def _serve(self, client: socket.socket) -> None:
        upstream = socket.create_connection(self.upstream)
        answered = threading.Event()
        answered.set()  # the first client bytes start a request
        back = threading.Thread(target=self._pump_back, args=(upstream, client, answered), daemon=True)
        back.start()
        try:
            while data := client.recv(_CHUNK):
                line = _REQUEST_LINE.match(data) if answered.is_set() else None
                if line:  # a new request: the round trip of a remote store
                    answered.clear()
                    kind = request_kind(line.group(1).decode(), line.group(2).decode())
                    with self._lock:
                        self.requests += 1
                        self.kinds[kind] += 1
                    time.sleep(self.delay_s)  # the emulated latency itself, not a wait for anything
                upstream.sendall(data)
        except OSError:
            pass
        finally:
            _close(upstream)
            back.join()
            _close(client)

    def _pump_back(self, upstream: socket.socket, client: socket.socket, answered: threading.Event) -> None:
        try:
            while data := upstream.recv(_CHUNK):
                answered.set()
                with self._lock:
                    self.bytes_out += len(data)
                client.sendall(data)
        except OSError:
            pass
        finally:
            _close(client)


def _close(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()
