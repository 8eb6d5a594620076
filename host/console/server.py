# SPDX-License-Identifier: MIT
"""The console's HTTP server: one page, its numbers and the live view, from a `StatusBoard`.

    with ConsoleServer(board, ConsoleConfig.parse("127.0.0.1:8080")).start() as server:
        print(server.url)           # http://127.0.0.1:8080/

Endpoints (GET; anything else is 404, other methods 501):

* ``/`` (and ``/index.html``): the page, one self-contained HTML file (no external URL: it works
  on a closed network). It polls ``status.json`` about 10 times a second and shows the view.
* ``/status.json``: `StatusBoard.snapshot()` (schema in `host.console.board`) with the server's
  counters added to ``video``: ``streams`` (MJPEG clients now), ``frames_sent`` and
  ``frames_skipped`` (frames a client never got because it was slower than the renderer).
  At most 50 ms old (one snapshot serves every page polling meanwhile). ``Cache-Control: no-store``.
* ``/stream.mjpg``: the live rendered view, ``multipart/x-mixed-replace; boundary=blobcapframe``,
  one ``image/jpeg`` part (with Content-Length) per new frame, at most `max_fps` a second per
  client. Each part is followed at once by the next boundary, because browsers show a part only
  when its closing boundary has arrived.
* ``/frame.jpg``: the latest frame alone (503 while there is none).

Real-time rules (DESIGN.md section 5): the server only reads the board; it never holds a lock the
fusion loop waits for longer than the board's few stores. Each client has its own thread (a
`ThreadingHTTPServer`, daemon threads). An MJPEG client always gets the newest frame, so a slow
one skips frames rather than queueing them (the stream's socket buffer is kept small for this,
`ConsoleConfig.stream_buffer_bytes`); a client that takes no bytes for `send_timeout_s`
(stalled, or gone without closing) is dropped. Nothing a browser does reaches the loop.

Security: there is no authentication. The default address is loopback; binding any other
address logs a one-line warning (`start`).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import socket
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from hal.errors import ConfigError, DeviceError

__all__ = ["DEFAULT_ADDRESS", "BOUNDARY", "ConsoleConfig", "ConsoleServer", "page_html"]

logger = logging.getLogger(__name__)

DEFAULT_ADDRESS = "127.0.0.1:8080"
BOUNDARY = "blobcapframe"
_STATUS_MAX_AGE_S = 0.05


@dataclass(frozen=True)
class ConsoleConfig:
    """Where and how the console serves. host, port: the address (port 0: any free port).
    max_fps: the most MJPEG frames a second per client. poll_s: how often a stream looks for a new
    frame. send_timeout_s: a client that takes no bytes for this long is dropped.
    stream_buffer_bytes: the kernel send buffer of a stream's socket. Small on purpose: frames
    queued there are frames the client will see late, so a client slower than the renderer should
    block the writer (which then sends the newest frame) rather than fill a deep buffer with old
    ones. On Linux TCP_NOTSENT_LOWAT also makes each send wait until the previous frame is on the wire."""

    host: str = "127.0.0.1"
    port: int = 8080
    max_fps: float = 30.0
    poll_s: float = 0.01
    send_timeout_s: float = 10.0
    stream_buffer_bytes: int = 32 * 1024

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

    @classmethod
    def parse(cls, address: str, **options: Any) -> "ConsoleConfig":
        """``HOST:PORT``, ``[IPV6]:PORT``, ``:PORT`` (loopback) or ``PORT``. Raises ConfigError."""
        text = address.strip()
        host, port = "127.0.0.1", text
        if text.startswith("["):
            head, sep, port = text[1:].partition("]:")
            host = head if sep else text
        elif ":" in text:
            host, _, port = text.rpartition(":")
            host = host or "127.0.0.1"
        try:
            return cls(host=host, port=int(port), **options)
        except ValueError:
            raise ConfigError(f"console address {address!r}: expected HOST:PORT, e.g. {DEFAULT_ADDRESS} "
                              "(port 0-65535)") from None


def page_html() -> bytes:
    """The page (package data: host/console/page.html)."""
    return resources.files("host.console").joinpath("page.html").read_bytes()


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return host == "localhost"


class _Server(ThreadingHTTPServer):
    daemon_threads = True            # a stuck client never keeps the process alive
    allow_reuse_address = True       # restart at once on the same port (TIME_WAIT)
    console: "ConsoleServer"

    def handle_error(self, request: Any, client_address: Any) -> None:
        # A browser closing a stream is routine; say it quietly instead of a traceback on stderr.
        logger.debug("console: client %s: connection ended with an error", client_address, exc_info=True)


class _Server6(_Server):
    address_family = socket.AF_INET6


class _Handler(BaseHTTPRequestHandler):
    server_version = "blobcap-console"
    protocol_version = "HTTP/1.1"    # keep-alive: the page's 10 polls a second reuse one connection
    server: _Server

    def setup(self) -> None:
        # Before the buffered files are made: bounds idle keep-alive connections and stalled streams.
        self.timeout = self.server.console.config.send_timeout_s
        super().setup()

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        logger.debug("console: %s %s", self.address_string(), format % args)

    def do_GET(self) -> None:  # noqa: N802 - the base class's name
        console = self.server.console
        path = self.path.split("?", 1)[0]
        try:
            if path in ("/", "/index.html"):
                self._send(HTTPStatus.OK, "text/html; charset=utf-8", console.page)
            elif path == "/status.json":
                self._send(HTTPStatus.OK, "application/json", console.status_json())
            elif path == "/stream.mjpg":
                self._stream(console)
            elif path == "/frame.jpg":
                frame = console.board.latest_frame()
                if frame is None:
                    self._send(HTTPStatus.SERVICE_UNAVAILABLE, "text/plain; charset=utf-8", b"no frame yet\n")
                else:
                    self._send(HTTPStatus.OK, "image/jpeg", frame[1])
            elif path == "/favicon.ico":
                self._send(HTTPStatus.NO_CONTENT, "image/x-icon", b"")
            else:
                self._send(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"not found\n")
        except (ConnectionError, TimeoutError):   # the client left, or took nothing for send_timeout_s
            self.close_connection = True

    def _send(self, status: HTTPStatus, content_type: str, body: bytes) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        if content_type.startswith("text/html"):
            # The page needs nothing from elsewhere; the policy makes sure it never tries.
            self.send_header("Content-Security-Policy", "default-src 'self'; img-src 'self' data: blob:; "
                                                        "style-src 'unsafe-inline'; script-src 'unsafe-inline'")
        self.end_headers()
        if body:
            self.wfile.write(body)

    def _stream(self, console: "ConsoleServer") -> None:
        self.close_connection = True
        with contextlib.suppress(OSError):
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, console.config.stream_buffer_bytes)
        if hasattr(socket, "TCP_NOTSENT_LOWAT"):   # Linux: queue no frame behind one not yet on the wire
            with contextlib.suppress(OSError):
                self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NOTSENT_LOWAT, 4096)
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(f"--{BOUNDARY}\r\n".encode())
        interval_s = 1.0 / console.config.max_fps
        last: int | None = None
        stopping = console.stopping
        with console.stream_opened():
            while not stopping.is_set():
                frame = console.board.latest_frame()
                if frame is None or frame[0] == last:
                    stopping.wait(console.config.poll_s)
                    continue
                counter, jpeg = frame
                t_sent = time.monotonic()
                # Blocks only this client's thread; the socket timeout ends a stalled one.
                self.wfile.write(b"Content-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg) + jpeg +
                                 f"\r\n--{BOUNDARY}\r\n".encode())
                console.count_frame(skipped=0 if last is None else max(0, counter - last - 1))
                last = counter
                stopping.wait(max(0.0, interval_s - (time.monotonic() - t_sent)))


class ConsoleServer:
    """The console's HTTP server on a daemon thread (module docstring). `start()` binds and serves;
    `close()` stops serving and ends the streams."""

    def __init__(self, board: Any, config: ConsoleConfig | None = None) -> None:
        self.board = board
        self.config = config or ConsoleConfig()
        self.page = page_html()
        self.stopping = threading.Event()
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._streams = 0
        self._frames_sent = 0
        self._frames_skipped = 0
        self._status_lock = threading.Lock()
        self._status: tuple[float, bytes] | None = None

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
        self.stopping.clear()
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="blobcap-console", daemon=True)
        self._thread.start()
        if not is_loopback(self.address[0]):
            logger.warning("console on %s is reachable from other machines and has no authentication: anyone who "
                           "can reach it sees the capture", self.url)
        logger.info("console: %s", self.url)
        return self

    @property
    def address(self) -> tuple[str, int]:
        if self._httpd is None:
            raise RuntimeError("the console server is not running")
        host, port = self._httpd.server_address[:2]
        return str(host), int(port)

    @property
    def url(self) -> str:
        host, port = self.address
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{port}/"

    def status(self) -> dict[str, Any]:
        """The board's snapshot with the server's video counters."""
        snap = self.board.snapshot()
        with self._lock:
            snap.setdefault("video", {}).update(streams=self._streams, frames_sent=self._frames_sent,
                                                frames_skipped=self._frames_skipped)
        return snap

    def status_json(self) -> bytes:
        """`status()` encoded, shared by the requests of one `_STATUS_MAX_AGE_S`: however many
        pages poll, the snapshot (Python work beside the fusion loop) is made ~20 times a second at most."""
        with self._status_lock:
            now = time.monotonic()
            if self._status is None or now - self._status[0] >= _STATUS_MAX_AGE_S:
                body = json.dumps(self.status(), allow_nan=False, separators=(",", ":")).encode()
                self._status = (now, body)
            return self._status[1]

    @contextlib.contextmanager
    def stream_opened(self):
        with self._lock:
            self._streams += 1
        try:
            yield
        finally:
            with self._lock:
                self._streams -= 1

    def count_frame(self, skipped: int) -> None:
        with self._lock:
            self._frames_sent += 1
            self._frames_skipped += skipped

    def close(self) -> None:
        """Stop serving; open streams end within `poll_s` (a stalled one at its send timeout)."""
        self.stopping.set()
        httpd, self._httpd = self._httpd, None
        if httpd is not None:
            httpd.shutdown()
            httpd.server_close()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> "ConsoleServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
