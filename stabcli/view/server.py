"""The view's HTTP server: the page, its pictures and its numbers.

Why the standard library's :class:`~http.server.ThreadingHTTPServer`: a view
has a handful of clients (an operator's laptop, a tablet), and every one of
them must be unable to slow the run. A thread per connection gives exactly
that isolation with blocking sockets and no event loop to share, it adds no
dependency to a robot's image, and everything it serves is plain HTTP that
any browser speaks:

* ``GET /`` the page (one self-contained file, no CDN: robots run offline);
* ``GET /frame.jpg?after=N`` the newest picture newer than ``N``, waited
  for up to 2 s (204 when none came, 410 once the stream has ended). The
  page asks for the next one only when it has shown the last, so at most one
  picture per page is ever in flight: a slow page sees fewer pictures, never
  older ones, and no queue grows anywhere (MJPEG would fill socket buffers
  with stale frames instead);
* ``GET /events`` server-sent events: ``info`` once, ``rows`` (JSON lists)
  about 10 times a second, ``status`` twice a second and ``end``;
* ``GET /status.json`` the same info and status, once (tests, scripts).

Each socket has a send timeout, so a client that never reads is dropped
after ``CLIENT_TIMEOUT_S`` and its thread ends. Connections are limited to
``MAX_CLIENTS``; when the view is full, a new one takes the place of one that
is only waiting for a request (the address holding the most goes first, the
longest idle of it), so idle or trickling sockets, which need no token, can
never lock the operator out; connections being answered are never dropped. With a token (any bind other
than loopback), every request but the page itself must carry it. Without
one (loopback), the Host header must name the loopback, so a web page
elsewhere cannot reach the view through a DNS name rebound to 127.0.0.1.
"""

from __future__ import annotations

import errno
import hmac
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from ..errors import StabError
from .address import ViewAddress, is_loopback, view_url
from .hub import Hub

CLIENT_TIMEOUT_S = 10.0
FRAME_WAIT_S = 2.0
ROWS_EVERY_S = 0.1
STATUS_EVERY_S = 0.5
MAX_CLIENTS = 32
SEND_BUFFER_BYTES = 256 * 1024
ROWS_PER_EVENT = 2000  # a finished run's trace is sent in pieces the page can parse between paints

_PAGE: bytes | None = None


def page_bytes() -> bytes:
    """The page, read once from the package (``stabcli/view/page.html``)."""
    global _PAGE
    if _PAGE is None:
        _PAGE = resources.files(__package__).joinpath("page.html").read_bytes()
    return _PAGE


_CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
        "img-src 'self' blob:; connect-src 'self'; base-uri 'none'; form-action 'none'")


class _Server(ThreadingHTTPServer):
    daemon_threads = True  # a client stuck in a write never keeps the process alive
    block_on_close = False
    allow_reuse_address = True

    def __init__(self, address: ViewAddress, hub: Hub, token: str | None):
        self.address_family = socket.AF_INET6 if ":" in address.host else socket.AF_INET
        self.hub = hub
        self.token = token
        self.loopback = address.loopback
        self.event_streams = 0
        self._count = threading.Lock()
        #: every connection counted: socket -> [client address, waiting for a request since (None: answering)]
        self.conns: dict = {}
        super().__init__((address.host, address.port), _Handler)

    @property
    def clients(self) -> int:
        return len(self.conns)

    def process_request(self, request, client_address):
        with self._count:
            if len(self.conns) >= MAX_CLIENTS:
                victim = self._idlest()
                if victim is None:  # every one is being answered: the newcomer waits for its browser's retry
                    self.shutdown_request(request)
                    return
                self.conns.pop(victim)
                try:
                    victim.shutdown(socket.SHUT_RDWR)  # its blocked read returns; its thread ends
                except OSError:
                    pass
            self.conns[request] = [client_address[0], time.monotonic()]
        super().process_request(request, client_address)

    def _idlest(self):
        """The connection to drop for a newcomer: waiting, of the address that holds most, longest idle."""
        held: dict = {}
        for host, _ in self.conns.values():
            held[host] = held.get(host, 0) + 1
        # Waiting a while (1 s): a connection just accepted, or reading its request's last header
        # line, is about to be answered, not idle.
        settled = time.monotonic() - 1.0
        waiting = [(held[host], -since, sock) for sock, (host, since) in self.conns.items()
                   if since is not None and since < settled]
        return max(waiting, key=lambda w: w[:2])[2] if waiting else None

    def waiting(self, request, yes: bool) -> bool:
        """Mark ``request`` as waiting for its next request (droppable) or being answered; False if it
        was dropped for a newcomer meanwhile."""
        with self._count:
            if request not in self.conns:
                return False
            self.conns[request][1] = time.monotonic() if yes else None
            return True

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._count:
                self.conns.pop(request, None)

    def handle_error(self, request, client_address):
        pass  # a browser closed mid-answer: nothing the run or the operator should hear about


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive: a page's picture requests share one connection
    timeout = CLIENT_TIMEOUT_S
    server: _Server

    def setup(self):
        super().setup()
        # A small send buffer: a client that stops reading blocks its own thread after a few
        # pictures (then times out) instead of having megabytes of stale ones queued for it.
        self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)

    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass  # stderr carries the progress bar and the summary, not an access log

    def handle_one_request(self):
        self.server.waiting(self.connection, True)  # reading a request line: a newcomer may take the place
        super().handle_one_request()

    def parse_request(self) -> bool:
        whole = super().parse_request()  # its headers read too: trickled, they leave it droppable
        if whole and not self.server.waiting(self.connection, False):  # answered to its end, never dropped
            self.close_connection = True  # dropped for a newcomer as its request came in: no answer
            return False
        return whole

    def do_GET(self):  # noqa: N802 - the base class's name
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        if not self._host_ok():
            return self._text(403, "this view answers to 127.0.0.1 or localhost only")
        if url.path in ("/", "/index.html"):
            return self._send(200, page_bytes(), "text/html; charset=utf-8", {"Content-Security-Policy": _CSP})
        if url.path == "/favicon.ico":
            return self._send(204, b"", "image/x-icon")
        route = {"/frame.jpg": self._frame, "/events": self._events, "/status.json": self._status}.get(url.path)
        if route is None:
            return self._text(404, "not found")
        if not self._token_ok(query):
            return self._text(403, "this view needs the token of the URL stabilize printed (?token=...)")
        try:
            route(query)
        except (ConnectionError, TimeoutError, OSError):
            self.close_connection = True  # the page went away or stopped reading: drop it, quietly

    # ------------------------------------------------------------------ checks

    def _host_ok(self) -> bool:
        if self.server.token is not None or not self.server.loopback:
            return True
        host = self.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        return is_loopback(name.strip("[]"))

    def _token_ok(self, query: dict) -> bool:
        token = self.server.token
        if token is None:
            return True
        given = (query.get("token") or [""])[0]
        return hmac.compare_digest(given.encode(), token.encode())

    # ------------------------------------------------------------------ answers

    def _send(self, code: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if body:
            self.wfile.write(body)

    def _text(self, code: int, text: str) -> None:
        self._send(code, text.encode() + b"\n", "text/plain; charset=utf-8")

    def _frame(self, query: dict) -> None:
        hub = self.server.hub
        try:
            after = int((query.get("after") or ["0"])[0])
        except ValueError:
            return self._text(400, "after must be a picture number")
        got = hub.wait_jpeg(after, FRAME_WAIT_S)
        if got is None:
            return self._send(410 if hub.ended else 204, b"", "text/plain")
        seq, frame, data = got
        self._send(200, data, "image/jpeg", {"X-Seq": str(seq), "X-Frame": str(frame)})

    def _status(self, query: dict) -> None:
        hub = self.server.hub
        with hub.cv:
            body = {"info": hub.info, "status": hub.status, "ended": hub.ended, "rows": hub.row_seq}
        self._send(200, json.dumps(body).encode(), "application/json")

    def _event(self, name: str, data) -> None:
        self.wfile.write(f"event: {name}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode())

    def _events(self, query: dict) -> None:
        srv, hub = self.server, self.server.hub
        self.close_connection = True  # a stream of unknown length ends with its connection
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(b"retry: 1000\n\n")
        with srv._count:
            srv.event_streams += 1
        try:
            self._stream_events(hub)
        finally:
            with srv._count:
                srv.event_streams -= 1

    def _stream_events(self, hub: Hub) -> None:
        while True:  # a two-pass run starts its stream only after the first pass
            with hub.cv:
                hub.cv.wait_for(lambda: hub.info is not None or hub.ended, STATUS_EVERY_S * 4)
                info = hub.info
            if info is not None or hub.ended:
                break
            self.wfile.write(b": waiting for the first frame\n\n")  # a comment: finds pages that left
        if info is not None:
            self._event("info", info)
        seq, status_at = 0, 0.0
        while True:
            ended = hub.ended  # read first: rows added before the end are all sent below
            rows, seq = hub.rows_after(seq)
            for i in range(0, len(rows), ROWS_PER_EVENT):
                self._event("rows", rows[i:i + ROWS_PER_EVENT])
            now = time.monotonic()
            if ended or now - status_at >= STATUS_EVERY_S:
                self._event("status", hub.status)
                status_at = now
            if ended:
                self._event("end", {})
                self.wfile.flush()
                return
            time.sleep(ROWS_EVERY_S)  # batch the rows: ~10 events a second whatever the frame rate
            hub.wait_rows(seq, STATUS_EVERY_S)


class ViewServer:
    """Serve ``hub`` at ``address`` on a thread of its own, from now until :meth:`close`.

    The socket is bound here, so a port in use fails before the run starts.
    """

    def __init__(self, hub: Hub, address: ViewAddress, token: str | None = None):
        try:
            self._httpd = _Server(address, hub, token)
        except socket.gaierror:
            raise StabError(f"{address}: unknown host {address.host!r}") from None
        except OSError as e:
            reason = {errno.EADDRINUSE: "address already in use (another view? pick a port with --view HOST:PORT)",
                      errno.EADDRNOTAVAIL: "not an address of this machine",
                      errno.EACCES: "permission denied (ports below 1024 need privileges)"}.get(e.errno)
            raise StabError(f"{address}: cannot listen there ({reason or e.strerror or e})") from None
        self.hub = hub
        self.address = address
        self.token = token
        self.port = self._httpd.server_address[1]
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="stabcli-view-server", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The address to open (with the token when there is one)."""
        return view_url(self.address.host, self.port, self.token)

    def wait_for_pages(self, timeout_s: float) -> None:
        """Give pages still streaming events up to ``timeout_s`` to receive the end of the stream."""
        deadline = time.monotonic() + timeout_s
        while self._httpd.event_streams and time.monotonic() < deadline:
            time.sleep(0.02)

    def close(self) -> None:
        """Stop accepting; clients still connected are dropped by their own timeouts. Safe twice."""
        if self._thread.is_alive():
            self._httpd.shutdown()
            self._thread.join(timeout=2.0)
        self._httpd.server_close()
