# SPDX-License-Identifier: MIT
"""The stream fan-out: one thread serves every ``/stream.mjpg`` client from one shared frame (and,
with `sse_event` as its part, every ``/pose.events`` client from one shared pose event).

    fanout = Fanout(board.latest_frame, FanoutConfig(max_streams=64)).start()
    events = Fanout(board.pose_event, FanoutConfig(max_fps=120, poll_s=None), part=sse_event).start()
    board.subscribe(events.notify)   # push mode: the producer hands each new pose over itself
    fanout.adopt(sock, head)      # an HTTP handler hands over a socket after parsing its request
    fanout.counters()             # streams, frames_sent, frames_skipped, refused, dropped
    fanout.close()

Why one thread and not one per client: the frame provider (the render worker's `latest_jpeg`)
and the fusion loop share the GIL with the console. N client threads each polling the provider
and waking per frame cost the loop N times what one does, and 50 browsers made the host's pose
rate drop. Here the cost of a new frame is one provider call, one multipart part built (bytes
shared by every client), then one non-blocking ``send`` per client that can take bytes: the
producer is never waited for, and a client is never waited for either.

Push mode (``poll_s=None``, the pose events): the producer's thread calls `Fanout.notify` after
each new frame and does that work itself (the event encoded once, ~30 µs, then a non-blocking
``send`` per viewer, ~10 µs); the stream thread wakes only for what is left (a new viewer, bytes a
socket did not take, a client not yet due, a stall). Measured (``blobcap-host bench --watch``):
handing each pose to the stream thread instead, whether it polled 30, 60 or 120 times a second
or was woken per pose, cost ~0.35 ms of CPU a pose, ten times the work itself, in the two
threads' hand-overs of the GIL.

Rules, each client on its own:

* It always starts the newest frame: a client slower than the renderer finishes the part it is
  in (a multipart part cannot be cut short) and then jumps to the latest, the frames it never got
  counted in ``frames_skipped``. Nothing queues up per client beyond the part being written.
* At most `max_fps` parts a second start for it.
* A client that takes no byte for `send_timeout_s` while a part is pending (stalled, or gone
  without closing) is dropped (``dropped``); one that closes is noticed by its socket reading EOF.
* At most `max_streams` at once: `adopt` says no beyond that (the server answers 503).
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["BOUNDARY", "FanoutConfig", "Fanout", "mjpeg_part", "opening_boundary", "StreamCounters", "sse_event",
           "SSE_OPENING"]

logger = logging.getLogger(__name__)

BOUNDARY = "blobcapframe"


def opening_boundary() -> bytes:
    """What follows the response head: the first boundary (each part then ends with the next one)."""
    return f"--{BOUNDARY}\r\n".encode()


def mjpeg_part(jpeg: bytes) -> bytes:
    """One ``image/jpeg`` part of the multipart body, followed at once by the next boundary:
    browsers show a part only when its closing boundary has arrived."""
    return (b"Content-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg) + jpeg +
            f"\r\n--{BOUNDARY}\r\n".encode())


# Server-sent events: a browser's EventSource reconnects this many ms after the stream ends.
SSE_OPENING = b"retry: 1000\n\n"


def sse_event(data: bytes) -> bytes:
    """One server-sent event carrying `data` (one line: JSON has no raw newline)."""
    if b"\n" in data or b"\r" in data:
        raise ValueError("an event's data must be one line")
    return b"data: " + data + b"\n\n"


@dataclass(frozen=True)
class FanoutConfig:
    """max_fps: the most parts a second per client. poll_s: how often the provider is asked for a
    new frame (while a client is connected; never otherwise, so an unwatched renderer can idle);
    None: push mode, the producer calls `Fanout.notify` for each new frame instead.
    send_timeout_s: a client with a part pending that takes no byte this long is dropped.
    stream_buffer_bytes: each stream socket's kernel send buffer (small: frames queued there
    are frames the client sees late). max_streams: clients at once."""

    max_fps: float = 30.0
    poll_s: float | None = 0.01
    send_timeout_s: float = 10.0
    stream_buffer_bytes: int = 32 * 1024
    max_streams: int = 64


@dataclass(frozen=True)
class StreamCounters:
    """streams: connected now. frames_sent: parts written whole. frames_skipped: newer frames a
    client never got because it was slower than the renderer. refused: clients turned away (full).
    dropped: clients ended for taking no bytes for send_timeout_s. bytes_sent: everything written,
    heads included."""

    streams: int = 0
    frames_sent: int = 0
    frames_skipped: int = 0
    refused: int = 0
    dropped: int = 0
    bytes_sent: int = 0


class _Client:
    __slots__ = ("sock", "name", "pending", "is_frame", "last", "due", "progress", "mask", "gone")

    def __init__(self, sock: socket.socket, name: str, head: bytes, now: float) -> None:
        self.sock = sock
        self.name = name
        self.pending: memoryview | None = memoryview(head)   # the bytes still to write, or None: idle
        self.is_frame = False         # whether `pending` is a frame's part (counted when written whole)
        self.last: int | None = None  # the counter of the last frame started
        self.due = now                # when the next part may start (max_fps)
        self.progress = now           # when it last took bytes
        self.mask = 0                 # the selector events it is registered for
        self.gone = False             # closed, or a send failed: ended by the stream thread


class Fanout:
    """The stream thread (module docstring). frames: () -> (counter, payload bytes) | None, called
    from this thread only. part: payload -> the bytes of one part (`mjpeg_part`, `sse_event`).
    clock: monotonic seconds (passed in for tests)."""

    def __init__(self, frames: Callable[[], tuple[int, bytes] | None], config: FanoutConfig | None = None,
                 clock: Callable[[], float] = time.monotonic, *, part: Callable[[bytes], bytes] = mjpeg_part,
                 name: str = "blobcap-console-stream") -> None:
        self.frames = frames
        self.part = part
        self.name = name
        self.config = config or FanoutConfig()
        self._clock = clock
        self._lock = threading.Lock()         # guards _incoming, _count and the counters, never I/O
        self._incoming: list[_Client] = []
        self._count = 0                       # clients adopted and not yet ended (the bound's count)
        self._sent = self._skipped = self._refused = self._dropped = self._bytes = 0
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._thread_id: int | None = None
        # The clients and the newest part: the stream thread's, and `notify`'s in push mode, under
        # `_io` (held only for non-blocking work: a send the socket takes or refuses at once).
        self._io = threading.Lock()
        self._clients: dict[socket.socket, _Client] = {}
        self._counter: int | None = None
        self._part = b""
        # The stream thread's wake-up: a byte here ends its wait (a new client, bytes a producer's
        # send left, close).
        self._poke_r, self._poke_w = socket.socketpair()
        self._poke_r.setblocking(False)
        self._poke_w.setblocking(False)

    # -- any thread ----------------------------------------------------------------------------------

    def start(self) -> "Fanout":
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        return self

    def adopt(self, sock: socket.socket, head: bytes, name: str = "") -> bool:
        """Take over `sock` (its request read) to stream to it, `head` (the response head and the
        opening boundary) first. False, and `sock` left alone, when `max_streams` are streaming.
        From here the fan-out owns the socket and closes it."""
        with self._lock:
            if self._count >= self.config.max_streams or self._stopping.is_set():
                self._refused += 1
                return False
            self._count += 1
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.config.stream_buffer_bytes)
        if hasattr(socket, "TCP_NOTSENT_LOWAT"):   # Linux: queue no frame behind one not yet on the wire
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NOTSENT_LOWAT, 4096)
        sock.setblocking(False)
        client = _Client(sock, name, head, self._clock())
        with self._lock:
            queued = not self._stopping.is_set()
            if queued:
                self._incoming.append(client)
        if not queued:             # closed meanwhile: the thread has drained its list, end this one here
            self._end(None, client, False)
        self._poke()
        return True

    def notify(self) -> None:
        """A new frame is there (`config.poll_s` None: push mode): called on the producer's
        thread. With nobody streaming, nothing (not even a `frames()` call). Otherwise `frames()`
        is asked once, its part built once, and each client ready for it is sent what its socket
        takes now (non-blocking: a slow client never holds the caller up; the stream thread
        writes the rest, woken only then)."""
        if not self._clients:      # a plain read: a viewer that has just come is served by the thread
            return
        with self._io:
            if self._take(self.frames()):
                self._feed(self._clock())

    def counters(self) -> StreamCounters:
        with self._lock:
            return StreamCounters(self._count, self._sent, self._skipped, self._refused, self._dropped, self._bytes)

    def close(self) -> None:
        """End every stream (their sockets closed) and the thread."""
        self._stopping.set()
        self._poke()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self._poke_r.close()
        self._poke_w.close()

    def _poke(self) -> None:
        """Wake the stream thread out of its wait (a byte on its self-pipe; one already there will do)."""
        with contextlib.suppress(OSError):     # BlockingIOError: the pipe is full, the thread is woken anyway
            self._poke_w.send(b"\0")

    # -- client state: the stream thread's, and with `notify` the producer's, under `_io` -------------

    def _take(self, frame: tuple[int, bytes] | None) -> bool:
        """Make `frame` (from `frames()`) the newest if it is new: its part built once, shared by all."""
        if frame is None or frame[0] == self._counter:
            return False
        self._counter, self._part = frame[0], self.part(frame[1])
        return True

    def _feed(self, now: float) -> None:
        """Start the newest part for every idle client due one, and send what each socket takes now."""
        counter, part = self._counter, self._part
        if counter is None:
            return
        interval_s = 1.0 / self.config.max_fps
        for c in self._clients.values():
            if c.pending is None and c.last != counter and now >= c.due and not c.gone:
                skipped = 0 if c.last is None else max(0, counter - c.last - 1)
                c.pending, c.is_frame, c.last = memoryview(part), True, counter
                # At most max_fps on average, with one frame of slack: frames that come
                # unevenly (a 30 fps renderer a few ms early) are sent, not skipped.
                c.due = max(c.due, now - interval_s) + interval_s
                c.progress = now       # the send timeout counts from when there is something to take
                if skipped:            # counted before the part goes out: the counters never lag what a client read
                    with self._lock:
                        self._skipped += skipped
                # Most sockets take a part at once: send it now; the thread waits for the socket
                # to be writable only for what it did not take.
                if not self._write(c, now):
                    c.gone = True
        if threading.get_ident() != self._thread_id and any(
                c.gone or c.pending is not None or c.last != counter for c in self._clients.values()):
            self._poke()       # bytes left, a client gone or not yet due: the stream thread's, now

    # -- the stream thread -----------------------------------------------------------------------------

    def _run(self) -> None:
        self._thread_id = threading.get_ident()
        cfg = self.config
        sel = selectors.DefaultSelector()
        sel.register(self._poke_r, selectors.EVENT_READ, None)
        clients = self._clients
        next_poll = 0.0
        try:
            while not self._stopping.is_set():
                with self._io:
                    with self._lock:
                        incoming, self._incoming = self._incoming, []
                    for c in incoming:
                        clients[c.sock] = c
                        sel.register(c.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, c)
                        c.mask = selectors.EVENT_READ | selectors.EVENT_WRITE
                    now = self._clock()
                    if clients and (incoming or (cfg.poll_s is not None and now >= next_poll)):
                        # Polled (the MJPEG frames), or in push mode once for a new client: it sees
                        # the newest frame at once, even when no new one comes.
                        if cfg.poll_s is not None:
                            next_poll = now + cfg.poll_s
                        self._take(self.frames())
                    self._feed(now)
                    self._settle(sel, now)
                    wait_s = self._wait_s(now, next_poll)
                events = sel.select(wait_s)
                with self._io:
                    for key, mask in events:
                        c = key.data
                        if c is None:                 # the self-pipe: drain it
                            with contextlib.suppress(OSError):
                                while self._poke_r.recv(4096):
                                    pass
                        elif c.sock not in clients:
                            continue
                        elif mask & selectors.EVENT_READ and not self._read(c):
                            c.gone = True
                        elif mask & selectors.EVENT_WRITE and c.pending is not None and not self._write(c, self._clock()):
                            c.gone = True
                    self._settle(sel, self._clock())
        except Exception:  # noqa: BLE001 - a bug here must end the streams, not hang them
            logger.exception("console: the stream thread failed; streams ended, new ones refused")
        finally:
            with self._io:
                with self._lock:
                    self._stopping.set()
                    incoming, self._incoming = self._incoming, []
                for c in list(clients.values()) + incoming:
                    self._end(sel if c.sock in clients else None, c, False)
                clients.clear()
            sel.close()

    def _settle(self, sel: selectors.BaseSelector, now: float) -> None:
        """End the clients gone or stalled (`send_timeout_s` with a part pending and no byte
        taken); watch the others for writability exactly while they have bytes pending."""
        for c in list(self._clients.values()):
            stalled = c.pending is not None and now - c.progress > self.config.send_timeout_s
            if c.gone or stalled:
                del self._clients[c.sock]
                self._end(sel, c, stalled and not c.gone)
                continue
            mask = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.pending is not None else 0)
            if mask != c.mask:
                sel.modify(c.sock, mask, c)
                c.mask = mask

    def _wait_s(self, now: float, next_poll: float) -> float:
        """How long the thread may wait for its sockets: to the next poll (polled), to the first
        client due the newest part it has not had (max_fps), and at most 0.25 s (the stall check;
        1 s with nobody watching: no provider calls then, the render worker idles when not asked)."""
        if not self._clients:
            return 1.0
        wait_s = 0.25
        if self.config.poll_s is not None:
            wait_s = min(wait_s, next_poll - now)
        for c in self._clients.values():
            if c.pending is None and self._counter is not None and c.last != self._counter:
                wait_s = min(wait_s, c.due - now)
        return max(0.0, wait_s)

    @staticmethod
    def _read(c: _Client) -> bool:
        """Whether the client is still there (it sends nothing after its request: EOF means gone)."""
        try:
            return bool(c.sock.recv(4096))
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False

    def _write(self, c: _Client, now: float) -> bool:
        """Send what the socket takes now; False when the client is gone."""
        assert c.pending is not None
        try:
            n = c.sock.send(c.pending)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False
        if n:
            c.progress = now
            c.pending = c.pending[n:] if n < len(c.pending) else None
            with self._lock:
                self._bytes += n
                if c.pending is None and c.is_frame:
                    self._sent += 1
        return True

    def _end(self, sel: selectors.BaseSelector | None, c: _Client, stalled: bool) -> None:
        if sel is not None:
            with contextlib.suppress(KeyError, ValueError, OSError):
                sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()
        with self._lock:
            self._count -= 1
            self._dropped += stalled
        if stalled:
            logger.info("console: stream client %s took nothing for %g s; dropped", c.name or "?",
                        self.config.send_timeout_s)
