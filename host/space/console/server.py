# SPDX-License-Identifier: MIT
"""The console's HTTP server: one page, its numbers and the live view, from a `StatusBoard`.

    with ConsoleServer(board, ConsoleConfig.parse("127.0.0.1:8080")).start() as server:
        print(server.url)           # http://127.0.0.1:8080/

Endpoints (GET, and the one POST below; anything else is 404, other methods 501):

* ``/`` (and ``/index.html``): the page, one HTML file and ``/three.min.js`` (no external URL: it
  works on a closed network). It polls ``status.json`` about 10 times a second and draws the 3-D
  view itself from ``scene.json`` and ``pose.events`` (or shows ``stream.mjpg`` on request).
* ``/status.json``: `StatusBoard.snapshot()` (schema in `host.space.console.board`) with the server's
  counters added to ``video``: ``streams`` (MJPEG clients now), ``max_streams``, ``frames_sent``,
  ``frames_skipped`` (frames a client never got because it was slower than the renderer),
  ``streams_refused`` (503s: full), ``streams_dropped`` (stalled clients ended), ``bytes_sent``;
  ``view3d``: the pose event streams' ``streams``, ``events_sent``, ``events_skipped``,
  ``bytes_sent``, ``refused``, ``dropped``; ``http``: the other responses' count and body bytes.
  At most 50 ms old (one snapshot serves every page polling meanwhile). ``Cache-Control: no-store``.
  Gzipped (``Content-Encoding: gzip``) when the request accepts it, as browsers do.
* ``/scene.json``: the static scene the page draws (`host.space.console.view.scene_description`:
  the rig's cameras, the pitch, the avatar's parts), or ``{"available": false, "reason": ...}``.
* ``/pose.events``: ``text/event-stream``, one server-sent event per new pose
  (`host.space.console.view.pose_event`, ~0.5 KB), pushed by the fusion loop as each pose is
  solved (encoded once, a non-blocking send per viewer) with one fan-out thread for the rest,
  as the MJPEG stream (at most 120 a second each; a slow viewer skips to the newest pose).
* ``/three.min.js``: three.js r111 (MIT; package data with its licence, host/space/console/vendor/).
* ``/stream.mjpg``: the live rendered view, ``multipart/x-mixed-replace; boundary=blobcapframe``,
  one ``image/jpeg`` part (with Content-Length) per new frame, at most `max_fps` a second per
  client. Each part is followed at once by the next boundary, because browsers show a part only
  when its closing boundary has arrived. At most `max_streams` clients at once; beyond that 503
  (with ``Retry-After``).
* ``/frame.jpg``: the latest frame alone (503 while there is none).
* ``/setup/cameras.json``: the cameras' set-up state (`host.setup.SetupHub.cameras`, and its
  counters as ``stats``); ``"available": false`` and the reason in a run without live edges.
* ``/setup/preview.jpg?camera=N&mode=frame|mask|classes&width=W``: camera N's newest preview
  (asking its edge for them while polled; ``X-Preview-Size: WxH``); 204 with ``X-Preview-Wait``
  until one has come.
* ``/setup/reply.json?id=K``: what set-up request K got so far (state, the edge's lines).
* POST ``/setup/request``: ``{"camera": N, "op": "background"|"learn"|"save", "args": {...}}``
  (`hal.setupwire.SetupRequest`) -> ``{"id": K}``; 409 with the reason when the edge cannot take
  it. Only with ``Content-Type: application/json`` and ``X-Blobcap-Console: 1``, which no other
  site's page can make a browser send (403 otherwise).

Real-time rules: the server only reads the board; it never holds a lock the fusion loop waits
for longer than the board's few stores. Requests are parsed on their own threads (a
`ThreadingHTTPServer`, daemon threads); a stream's socket is then handed to one stream thread
(`host.space.console.stream.Fanout`) that serves every stream from one shared copy of the newest frame,
asking the frame provider once per `poll_s` however many watch. A slow client skips frames rather
than queueing them (its socket buffer is kept small, `stream_buffer_bytes`); a client that takes
no bytes for `send_timeout_s` (stalled, or gone without closing) is dropped. Nothing a browser
does reaches the loop.

Access: bound to loopback, the console is open (only this machine reaches it). Bound anywhere
else it needs a token: `ConsoleConfig.token`, or one made at construction
(`secrets.token_urlsafe`) and printed in the start line as ``http://HOST:PORT/?token=...``. The
token is accepted in the query (``?token=``; the response then sets a cookie, so the page's own
requests, which carry no query, are let in), in that cookie, or as ``Authorization: Bearer``.
Missing: 401; wrong: 403; compared in constant time. An explicit token is required on loopback too.
Plain HTTP: the token keeps out whoever can reach the port, not whoever can read the network.
"""

from __future__ import annotations

import contextlib
import gzip
import hmac
import ipaddress
import json
import logging
import re
import secrets
import socket
import threading
import time
from dataclasses import dataclass, field, replace
from enum import Enum
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs

from hal.errors import ConfigError, DeviceError
from host.space.console.stream import SSE_OPENING, BOUNDARY, Fanout, FanoutConfig, opening_boundary, sse_event

__all__ = ["DEFAULT_ADDRESS", "BOUNDARY", "ConsoleConfig", "ConsoleServer", "Access", "check_token", "page_html",
           "is_loopback"]

logger = logging.getLogger(__name__)

DEFAULT_ADDRESS = "127.0.0.1:8080"
_STATUS_MAX_AGE_S = 0.05
SETUP_HEADER = "X-Blobcap-Console"
_MAX_BODY = 16384
_TOKEN_RE = re.compile(r"[A-Za-z0-9_.~-]{8,256}")    # URL- and cookie-safe as is: no quoting anywhere


@dataclass(frozen=True)
class ConsoleConfig:
    """Where and how the console serves. host, port: the address (port 0: any free port).
    max_fps: the most MJPEG frames a second per client. poll_s: how often the stream thread
    looks for a new frame. send_timeout_s: a client that takes no bytes for this long is dropped.
    stream_buffer_bytes: the kernel send buffer of a stream's socket. Small on purpose: frames
    queued there are frames the client will see late, so a client slower than the renderer
    should make the writer wait (which then sends the newest frame) rather than fill a deep
    buffer with old ones. On Linux TCP_NOTSENT_LOWAT also holds each frame until the previous one
    is on the wire. max_streams: MJPEG clients at once (503 beyond). token: the access token
    (module docstring); None: none on loopback, a fresh one anywhere else. Not in the repr, so
    logging a config does not leak it."""

    host: str = "127.0.0.1"
    port: int = 8080
    max_fps: float = 30.0
    poll_s: float = 0.01
    send_timeout_s: float = 10.0
    stream_buffer_bytes: int = 32 * 1024
    max_streams: int = 64
    token: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"console port must be 0-65535, not {self.port!r}")
        if not 0 < self.max_fps <= 240:
            raise ValueError(f"console max_fps must be in (0, 240], not {self.max_fps!r}")
        if not 0 < self.poll_s <= 1:
            raise ValueError(f"console poll_s must be in (0, 1], not {self.poll_s!r}")
        if not self.send_timeout_s > 0:
            raise ValueError(f"console send_timeout_s must be > 0, not {self.send_timeout_s!r}")
        if not 4096 <= self.stream_buffer_bytes <= 64 * 1024 * 1024:
            raise ValueError(f"console stream_buffer_bytes must be 4 KiB to 64 MiB, not {self.stream_buffer_bytes!r}")
        if not isinstance(self.max_streams, int) or not 1 <= self.max_streams <= 4096:
            raise ValueError(f"console max_streams must be 1-4096, not {self.max_streams!r}")
        if self.token is not None and not (isinstance(self.token, str) and _TOKEN_RE.fullmatch(self.token)):
            # The token itself is not echoed: the message may end up in a shared log.
            raise ConfigError("console token must be 8-256 characters of A-Z a-z 0-9 - _ . ~ "
                              "(e.g. python -c 'import secrets; print(secrets.token_urlsafe())')")

    @classmethod
    def parse(cls, address: str, **options: Any) -> "ConsoleConfig":
        """``HOST:PORT``, ``[IPV6]:PORT``, ``:PORT`` (loopback) or ``PORT``, each optionally as an
        ``http://`` URL (what a browser is given). Raises ConfigError."""
        text = address.strip().removeprefix("http://").rstrip("/")
        host, port = "127.0.0.1", text
        if text.startswith("["):
            head, sep, port = text[1:].partition("]:")
            host = head if sep else text
        elif ":" in text:
            host, _, port = text.rpartition(":")
            host = host or "127.0.0.1"
        try:
            port_number = int(port)
        except ValueError:
            port_number = -1
        try:
            return cls(host=host, port=port_number, **options)
        except ConfigError:
            raise                      # about an option (the token), not the address
        except ValueError:
            raise ConfigError(f"console address {address!r}: expected HOST:PORT, e.g. {DEFAULT_ADDRESS} "
                              "(port 0-65535)") from None

    def fanout(self) -> FanoutConfig:
        return FanoutConfig(max_fps=self.max_fps, poll_s=self.poll_s, send_timeout_s=self.send_timeout_s,
                            stream_buffer_bytes=self.stream_buffer_bytes, max_streams=self.max_streams)


def page_html() -> bytes:
    """The page (package data: host/space/console/page.html)."""
    return resources.files("host.space.console").joinpath("page.html").read_bytes()


def three_js() -> bytes:
    """three.js, minified (package data: host/space/console/vendor/, with its licence)."""
    return resources.files("host.space.console").joinpath("vendor/three.min.js").read_bytes()


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return host == "localhost"


# -- access --------------------------------------------------------------------------------------------


class Access(Enum):
    """What `check_token` found. OPEN: no token needed; QUERY: right token in the URL (set the
    cookie); COOKIE, HEADER: right token there; MISSING: none given (401); WRONG: a wrong one (403)."""

    OPEN = "open"
    QUERY = "query"
    COOKIE = "cookie"
    HEADER = "header"
    MISSING = "missing"
    WRONG = "wrong"

    @property
    def allowed(self) -> bool:
        return self in (Access.OPEN, Access.QUERY, Access.COOKIE, Access.HEADER)


def _same(given: str, token: str) -> bool:
    # Bytes, so a non-ASCII guess compares (in constant time) instead of raising TypeError.
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), token.encode())


def check_token(token: str | None, *, query: str = "", cookie: str | None = None, cookie_name: str = "",
                authorization: str | None = None) -> Access:
    """Whether a request may in (pure: the request's parts in, the verdict out). token: the
    console's (None: open). query: the URL's query string. cookie: the Cookie header.
    authorization: the Authorization header. Any place holding the right token lets it in; a
    wrong one anywhere else does not matter (a stale cookie beside a fresh ?token= link)."""
    if token is None:
        return Access.OPEN
    given: list[tuple[Access, str]] = [(Access.QUERY, v) for v in parse_qs(query).get("token", [])]
    if cookie and cookie_name:
        with contextlib.suppress(CookieError):
            morsel = SimpleCookie(cookie).get(cookie_name)
            if morsel is not None:
                given.append((Access.COOKIE, morsel.value))
    if authorization:
        scheme, _, value = authorization.strip().partition(" ")
        if scheme.lower() == "bearer":
            given.append((Access.HEADER, value.strip()))
    found = Access.MISSING
    for where, value in given:
        if _same(value, token):        # every candidate compared: the time says nothing about which
            found = where if not found.allowed else found
        elif found is Access.MISSING:
            found = Access.WRONG
    return found


class _Server(ThreadingHTTPServer):
    daemon_threads = True            # a stuck client never keeps the process alive
    allow_reuse_address = True       # restart at once on the same port (TIME_WAIT)
    # The listen backlog. socketserver's 5 made a burst of 50 connecting viewers lose SYNs and
    # retry them a second or more later (13 of 50 served after 1 s): accept is fast, the queue must be deep.
    request_queue_size = 256
    console: "ConsoleServer"

    def server_bind(self) -> None:
        super().server_bind()
        self.handed_off: set[socket.socket] = set()
        self.handed_off_lock = threading.Lock()

    def shutdown_request(self, request: Any) -> None:
        # A stream's socket belongs to the fan-out from its hand-off on: it closes it, not us.
        with self.handed_off_lock:
            if request in self.handed_off:
                self.handed_off.discard(request)
                return
        super().shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        # A browser closing a stream is routine; say it quietly instead of a traceback on stderr.
        logger.debug("console: client %s: connection ended with an error", client_address, exc_info=True)


class _Server6(_Server):
    address_family = socket.AF_INET6


class _Handler(BaseHTTPRequestHandler):
    server_version = "blobcap-console"
    protocol_version = "HTTP/1.1"    # keep-alive: the page's 10 polls a second reuse one connection
    server: _Server
    _set_cookie: str | None = None

    def setup(self) -> None:
        # Before the buffered files are made: bounds idle keep-alive connections and slow requests.
        self.timeout = self.server.console.config.send_timeout_s
        super().setup()

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        logger.debug("console: %s %s", self.address_string(), format % args)

    def _admit(self, console: "ConsoleServer", query: str) -> bool:
        """The access check of every request: False when refused (the refusal is sent)."""
        access = check_token(console.token, query=query, cookie=self.headers.get("Cookie"),
                             cookie_name=console.cookie_name, authorization=self.headers.get("Authorization"))
        self._set_cookie = None
        if not access.allowed:
            self._refuse(access)
            return False
        if access is Access.QUERY:
            # HttpOnly: no script needs it; SameSite=Strict: another site's page cannot use it.
            self._set_cookie = f"{console.cookie_name}={console.token}; Path=/; HttpOnly; SameSite=Strict"
        return True

    def do_GET(self) -> None:  # noqa: N802 - the base class's name
        console = self.server.console
        path, _, query = self.path.partition("?")
        try:
            if not self._admit(console, query):
                return
            if path in ("/", "/index.html"):
                self._send(HTTPStatus.OK, "text/html; charset=utf-8", console.page)
            elif path == "/status.json":
                if "gzip" in (self.headers.get("Accept-Encoding") or ""):
                    # A page polls it ten times a second: gzip takes its ~5 KB to ~1 KB a poll.
                    self._send(HTTPStatus.OK, "application/json", console.status_json(gzipped=True),
                               (("Content-Encoding", "gzip"), ("Vary", "Accept-Encoding")))
                else:
                    self._send(HTTPStatus.OK, "application/json", console.status_json())
            elif path == "/stream.mjpg":
                self._stream(console)
            elif path == "/pose.events":
                self._stream(console, events=True)
            elif path == "/scene.json":
                scene = console.board.scene_json() if hasattr(console.board, "scene_json") else None
                self._send(HTTPStatus.OK, "application/json",
                           scene or b'{"available":false,"reason":"this run has no scene to draw"}')
            elif path == "/three.min.js":
                self._send(HTTPStatus.OK, "text/javascript; charset=utf-8", console.three_js(),
                           cache="public, max-age=86400")
            elif path == "/frame.jpg":
                frame = console.board.latest_frame()
                if frame is None:
                    self._send(HTTPStatus.SERVICE_UNAVAILABLE, "text/plain; charset=utf-8", b"no frame yet\n")
                else:
                    self._send(HTTPStatus.OK, "image/jpeg", frame[1])
            elif path.startswith("/setup/"):
                self._setup_get(console, path, parse_qs(query))
            elif path == "/favicon.ico":
                self._send(HTTPStatus.NO_CONTENT, "image/x-icon", b"")
            else:
                self._send(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"not found\n")
        except (ConnectionError, TimeoutError):   # the client left, or took nothing for send_timeout_s
            self.close_connection = True

    def do_POST(self) -> None:  # noqa: N802 - the base class's name
        console = self.server.console
        path, _, query = self.path.partition("?")
        try:
            if not self._admit(console, query):
                return
            if path != "/setup/request":
                self._send(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"not found\n")
                return
            # A header no cross-site form can send, and JSON only: another site's page cannot
            # make a logged-in browser set an edge up (it would need a CORS preflight we never answer).
            if self.headers.get(SETUP_HEADER) != "1" or not (self.headers.get("Content-Type") or "").startswith(
                    "application/json"):
                self._text(HTTPStatus.FORBIDDEN, f"console: a set-up request needs Content-Type application/json "
                                                 f"and the header {SETUP_HEADER}: 1 (the console page sends both)")
                return
            length = int(self.headers.get("Content-Length") or 0)
            if not 0 < length <= _MAX_BODY:
                self._text(HTTPStatus.BAD_REQUEST, f"console: a set-up request body of {length} bytes; give 1.."
                                                   f"{_MAX_BODY} bytes of JSON")
                return
            try:
                body = json.loads(self.rfile.read(length))
                camera, op, args = int(body["camera"]), str(body["op"]), body.get("args") or {}
            except (ValueError, KeyError, TypeError) as exc:
                self._text(HTTPStatus.BAD_REQUEST, f"console: a set-up request is JSON {{\"camera\": N, \"op\": "
                                                   f"OP, \"args\": {{...}}}}: {exc}")
                return
            hub = self._hub(console)
            if hub is None:
                return
            from host.setup import SetupError

            try:
                rid = hub.request(camera, op, args)
            except SetupError as exc:
                self._text(HTTPStatus.CONFLICT, str(exc))
                return
            self._send(HTTPStatus.OK, "application/json", json.dumps({"id": rid}).encode())
        except (ConnectionError, TimeoutError):
            self.close_connection = True

    def _text(self, status: HTTPStatus, text: str) -> None:
        self._send(status, "text/plain; charset=utf-8", (text.rstrip("\n") + "\n").encode())

    def _hub(self, console: "ConsoleServer") -> Any:
        hub = getattr(console.board, "setup", None)
        if hub is None:
            self._text(HTTPStatus.NOT_FOUND, "console: no camera set-up in this run (it needs live edges: "
                                             "blobcap-host run or demo)")
        return hub

    def _setup_get(self, console: "ConsoleServer", path: str, q: dict[str, list[str]]) -> None:
        if path == "/setup/cameras.json" and getattr(console.board, "setup", None) is None:
            # Not an error for the page, which asks in every run: the panel is just not shown.
            self._send(HTTPStatus.OK, "application/json", json.dumps(
                {"cameras": [], "available": False, "reason": "no camera set-up in this run (it needs live edges: "
                                                              "blobcap-host run or demo)"}).encode())
            return
        hub = self._hub(console)
        if hub is None:
            return
        from host.setup import SetupError

        def arg(name: str, default: str | None = None) -> str:
            v = q.get(name, [default])[0]
            if v is None:
                raise ValueError(f"{name} is missing")
            return v

        try:
            if path == "/setup/cameras.json":
                self._send(HTTPStatus.OK, "application/json",
                           json.dumps({"cameras": hub.cameras(), "stats": hub.stats(), "available": True}).encode())
            elif path == "/setup/reply.json":
                got = hub.reply(int(arg("id")))
                if got is None:
                    self._text(HTTPStatus.NOT_FOUND, f"console: no set-up request {arg('id')} (too old, or not "
                                                     f"this host's)")
                else:
                    self._send(HTTPStatus.OK, "application/json", json.dumps(got).encode())
            elif path == "/setup/preview.jpg":
                camera, mode, width = int(arg("camera")), arg("mode", "frame"), int(arg("width", "320"))
                preview = hub.preview(camera, mode, width)
                if preview is None:    # asked for: 204 (no error for a page that polls), and why
                    self._send(HTTPStatus.NO_CONTENT, "text/plain; charset=utf-8", b"",
                               (("X-Preview-Wait", f"waiting for camera {camera}'s {mode} preview"),))
                else:
                    self._send(HTTPStatus.OK, "image/jpeg", preview.jpeg,
                               (("X-Preview-Size", f"{preview.size[0]}x{preview.size[1]}"),
                                ("X-Preview-Number", str(preview.number)), ("X-Preview-Seq", str(preview.seq))))
            else:
                self._text(HTTPStatus.NOT_FOUND, "not found")
        except ValueError as exc:
            self._text(HTTPStatus.BAD_REQUEST, f"console: {path}: {exc}")
        except SetupError as exc:
            self._text(HTTPStatus.CONFLICT, str(exc))

    def _refuse(self, access: Access) -> None:
        if access is Access.MISSING:
            body = b"console: a token is needed: open the URL the host printed at start (...?token=...)\n"
            self._send(HTTPStatus.UNAUTHORIZED, "text/plain; charset=utf-8", body,
                       (("WWW-Authenticate", 'Bearer realm="blobcap-console"'),))
        else:
            self._send(HTTPStatus.FORBIDDEN, "text/plain; charset=utf-8",
                       b"console: wrong token: open the URL the host printed at start (...?token=...)\n")

    def _send(self, status: HTTPStatus, content_type: str, body: bytes,
              extra: tuple[tuple[str, str], ...] = (), cache: str = "no-store") -> None:
        self.send_response(status)
        for key, value in self._headers(content_type, cache) + extra:
            self.send_header(key, value)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if body:
            self.wfile.write(body)
        self.server.console.count_sent(len(body))

    def _headers(self, content_type: str, cache: str = "no-store") -> tuple[tuple[str, str], ...]:
        out = [("Content-Type", content_type), ("Cache-Control", cache)]
        if content_type.startswith("text/html"):
            # The page needs nothing from elsewhere (three.js is served from here); the policy
            # makes sure it never tries.
            out.append(("Content-Security-Policy", "default-src 'self'; img-src 'self' data: blob:; "
                                                   "style-src 'unsafe-inline'; script-src 'self' 'unsafe-inline'"))
        if self._set_cookie is not None:
            out += [("Set-Cookie", self._set_cookie), ("Referrer-Policy", "no-referrer")]
        return tuple(out)

    def _stream(self, console: "ConsoleServer", events: bool = False) -> None:
        """Hand the socket to the fan-out (the MJPEG one, or with `events` the pose events') with
        the response head; this thread is then done."""
        self.close_connection = True
        lines = [f"{self.protocol_version} 200 OK", f"Server: {self.version_string()}",
                 f"Date: {self.date_time_string()}", "Connection: close"]
        kind = "text/event-stream" if events else f"multipart/x-mixed-replace; boundary={BOUNDARY}"
        lines += [f"{k}: {v}" for k, v in self._headers(kind)]
        head = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + (SSE_OPENING if events else opening_boundary())
        handed = self.server.handed_off
        with self.server.handed_off_lock:
            handed.add(self.connection)
        fanout = console.events if events else console.fanout
        if fanout.adopt(self.connection, head, self.address_string()):
            self.log_request(200)
            return
        with self.server.handed_off_lock:
            handed.discard(self.connection)
        limit = console.config.max_streams
        self._send(HTTPStatus.SERVICE_UNAVAILABLE, "text/plain; charset=utf-8",
                   f"console: {limit} streams already (max_streams); close a view, or serve more with "
                   f"ConsoleConfig(max_streams=...)\n".encode(), (("Retry-After", "5"),))


class ConsoleServer:
    """The console's HTTP server on a daemon thread (module docstring). `start()` binds and serves;
    `close()` stops serving and ends the streams. `token`: the access token (None: open)."""

    def __init__(self, board: Any, config: ConsoleConfig | None = None) -> None:
        self.board = board
        self.config = config or ConsoleConfig()
        self.page = page_html()
        self.token: str | None = self.config.token
        if self.token is None and not is_loopback(self.config.host):
            self.token = secrets.token_urlsafe(24)
        self.fanout = Fanout(board.latest_frame, self.config.fanout())
        # The 3-D view's pose events, pushed: the fusion loop hands each pose over itself
        # (`Fanout.notify`, subscribed in `start`; stream.py's docstring says why).
        events = getattr(board, "pose_event", None) or (lambda: None)
        self.events = Fanout(events, replace(self.config.fanout(), max_fps=120.0, poll_s=None),
                             part=sse_event, name="blobcap-console-events")
        self._three: bytes | None = None
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None
        self._status_lock = threading.Lock()
        self._status: tuple[float, bytes] | None = None
        self._status_gz: bytes | None = None
        self._responses = self._bytes_sent = 0
        self._count_lock = threading.Lock()

    def start(self) -> "ConsoleServer":
        """Bind and serve. Raises DeviceError when the address cannot be bound (in use, not ours)."""
        if self._httpd is not None:
            raise RuntimeError("the console server is already running")
        host = self.config.host
        cls = _Server6 if ":" in host else _Server
        try:
            httpd = cls((host, self.config.port), _Handler)
        except OSError as exc:
            raise DeviceError(f"console: cannot serve on {host}:{self.config.port} ({exc.strerror or exc}); "
                              "choose another with --console HOST:PORT, or --no-console") from exc
        httpd.console = self
        self._httpd = httpd
        self.fanout.start()
        self.events.start()
        if hasattr(self.board, "subscribe"):
            self.board.subscribe(self.events.notify)
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="blobcap-console", daemon=True)
        self._thread.start()
        if not is_loopback(self.address[0]):
            # A warning, so it shows whatever the log level: the operator needs this URL to get in.
            logger.warning("console: %s (reachable from other machines, with this token only; plain HTTP: "
                           "use it on a trusted network)", self.open_url)
        else:
            logger.info("console: %s", self.open_url)
        return self

    @property
    def address(self) -> tuple[str, int]:
        if self._httpd is None:
            raise RuntimeError("the console server is not running")
        host, port = self._httpd.server_address[:2]
        return str(host), int(port)

    @property
    def url(self) -> str:
        """The base URL (``http://HOST:PORT/``), without the token: join paths to it."""
        host, port = self.address
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{port}/"

    @property
    def open_url(self) -> str:
        """The URL to open: `url` with ``?token=`` when one is required."""
        return self.url if self.token is None else f"{self.url}?token={self.token}"

    @property
    def cookie_name(self) -> str:
        # Per port: cookies ignore the port, and two hosts on one machine must not overwrite each other's.
        return f"blobcap_console_{self.address[1] if self._httpd is not None else self.config.port}"

    def status(self) -> dict[str, Any]:
        """The board's snapshot with the server's video counters."""
        snap = self.board.snapshot()
        c = self.fanout.counters()
        snap.setdefault("video", {}).update(streams=c.streams, max_streams=self.config.max_streams,
                                            frames_sent=c.frames_sent, frames_skipped=c.frames_skipped,
                                            streams_refused=c.refused, streams_dropped=c.dropped,
                                            bytes_sent=c.bytes_sent)
        e = self.events.counters()
        with self._count_lock:
            snap["http"] = {"responses": self._responses, "bytes_sent": self._bytes_sent}   # streams not included
        snap["view3d"] = {"streams": e.streams, "events_sent": e.frames_sent, "events_skipped": e.frames_skipped,
                          "bytes_sent": e.bytes_sent, "refused": e.refused, "dropped": e.dropped}
        return snap

    def count_sent(self, n: int) -> None:
        """A response's body of `n` bytes went out (the pages' polls, the page, three.js)."""
        with self._count_lock:
            self._responses += 1
            self._bytes_sent += n

    def three_js(self) -> bytes:
        """three.js (package data, read once)."""
        if self._three is None:
            self._three = three_js()
        return self._three

    def status_json(self, gzipped: bool = False) -> bytes:
        """`status()` encoded (and gzipped, for the browsers that take it), shared by the requests
        of one `_STATUS_MAX_AGE_S`: however many pages poll, the snapshot (Python work beside the
        fusion loop) is made ~20 times a second at most, and compressed once."""
        with self._status_lock:
            now = time.monotonic()
            if self._status is None or now - self._status[0] >= _STATUS_MAX_AGE_S:
                body = json.dumps(self.status(), allow_nan=False, separators=(",", ":")).encode()
                self._status = (now, body)
                self._status_gz = None
            if not gzipped:
                return self._status[1]
            if self._status_gz is None:
                self._status_gz = gzip.compress(self._status[1], compresslevel=5, mtime=0)
            return self._status_gz

    def close(self) -> None:
        """Stop serving and end the streams (their sockets closed, a stalled one's too)."""
        httpd, self._httpd = self._httpd, None
        if httpd is not None:
            httpd.shutdown()
            httpd.server_close()
        if hasattr(self.board, "unsubscribe"):
            self.board.unsubscribe(self.events.notify)
        self.fanout.close()
        self.events.close()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> "ConsoleServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
