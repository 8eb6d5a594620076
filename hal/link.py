# SPDX-License-Identifier: MIT
"""Datagram links: how blob packets cross from an edge agent to the host.

    sender = open_sender("udp://10.0.0.2:5005")      # edge side
    receiver = open_receiver("udp://0.0.0.0:5005")   # host side
    sender.send(packet_bytes)                        # never blocks, never raises for the network
    got = receiver.recv(timeout_s=0.1)               # (bytes, t_received_ns) or None
    got = receiver.recv_from(timeout_s=0.1)          # (bytes, t_received_ns, "host:port") or None
    receiver.send_to(reply_bytes, source)            # back to that sender (clock sync)
    got = sender.recv(timeout_s=0.1)                 # a reply: (bytes, t_received_ns) or None

Schemes:

* ``udp://HOST:PORT``: a UDP socket. For a sender, HOST:PORT is where to send; for a receiver, the
  address to bind (``0.0.0.0`` for every interface, port 0 for any free port; `address` tells
  which). Options: ``rcvbuf`` (receiver socket buffer, bytes). Two-way: the host answers an
  edge's clock-sync requests on the same socket pair (`hal.clocksync`).
* ``mem://NAME``: an in-process pair for tests, a bounded queue per name (oldest dropped when
  full, like a socket buffer overflowing). Two-way like udp://: each sender is a source of its
  own.
* ``file://PATH``: a sender only, appending every datagram to a packet log (`hal.packetlog`) at
  PATH, relative to the working directory (``file:///abs/path`` for an absolute one). What an
  edge agent writes when it processes a take offline (`blobcap-host process`): nothing is lost,
  nothing answers. Options: ``fsync`` (push each flush to the disk).

A sender is fire and forget, as UDP is: a full socket buffer or an unreachable host (the ICMP
"port unreachable" a connected UDP socket reports on the next send) makes `send` return False and
count the failure in `errors`; the caller's real-time loop goes on. The receiver stamps each
datagram with the injected clock right after it arrives, so the host can measure network latency.
"""

from __future__ import annotations

import collections
import logging
import select
import socket
import struct
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hal.clock import Clock, SystemClock
from hal.errors import BadURL, ConfigError, DeviceError
from hal.url import Opt, Scheme, parse

if TYPE_CHECKING:
    from hal.auth import RigKey

UDP_SEND = Scheme("udp", "HOST:PORT", {}, target_required=True, summary="send datagrams to HOST:PORT")
UDP_RECV = Scheme("udp", "HOST:PORT", {"rcvbuf": Opt(int, 4 << 20, "socket receive buffer, bytes", min=4096),
                                       "filter": Opt(bool, True, "drop datagrams that do not start like a blobcap "
                                                                 "message in the kernel (Linux)")},
                  target_required=True, summary="receive datagrams on HOST:PORT (0.0.0.0 = every interface)")
MEM = Scheme("mem", "NAME", {"depth": Opt(int, 1024, "datagrams kept before the oldest is dropped", min=1)},
             target_required=True, summary="an in-process queue, for tests")
FILE = Scheme("file", "PATH", {"fsync": Opt(bool, False, "push each flush to the disk")}, target_required=True,
              summary="append every datagram to a packet log (offline processing)")


def _host_port(url: str, target: str) -> tuple[str, int]:
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise BadURL(f"bad link URL {url!r}: expected udp://HOST:PORT with a port 0-65535")
    return host.strip("[]") or "0.0.0.0", int(port)


@dataclass
class LinkStats:
    sent: int = 0
    errors: int = 0
    received: int = 0
    dropped: int = 0  # mem:// only: datagrams pushed out of a full queue


class UdpSender:
    two_way = True

    def __init__(self, url: str, host: str, port: int, clock: Clock | None = None) -> None:
        self.url = url
        self.clock = clock or SystemClock()
        self.stats = LinkStats()
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise DeviceError(f"{url}: cannot resolve host {host!r} ({exc.strerror})") from exc
        family, _, _, _, addr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        try:
            # Connected, so the kernel reports an unreachable port to us (ECONNREFUSED) instead of
            # silently, and sends need no address lookup.
            self._sock.connect(addr)
        except OSError as exc:
            self._sock.close()
            raise DeviceError(f"{url}: cannot address {host}:{port} ({exc.strerror})") from exc

    @property
    def errors(self) -> int:
        return self.stats.errors

    def send(self, data: bytes) -> bool:
        try:
            self._sock.send(data)
        except OSError:  # EAGAIN (buffer full), ECONNREFUSED, ENETUNREACH: counted, never fatal
            self.stats.errors += 1
            return False
        self.stats.sent += 1
        return True

    def recv(self, timeout_s: float) -> tuple[bytes, int] | None:
        """A datagram from the host (the connected address only), stamped on arrival, or None.
        An ICMP "port unreachable" left on the socket by an earlier send is consumed as None."""
        for attempt in (0, 1):
            try:
                data = self._sock.recv(65535)
            except BlockingIOError:
                if attempt:
                    return None
                ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
                if not ready:
                    return None
                continue
            except ConnectionRefusedError:
                return None
            t_received_ns = self.clock.now_ns()
            self.stats.received += 1
            return data, t_received_ns
        return None

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "UdpSender":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# A classic BPF program (Linux SO_ATTACH_FILTER) run by the kernel on every datagram before it is
# queued to the socket: offset 0 is the UDP header, the payload starts at 8. It keeps what starts
# with the blobcap magic and version and drops the rest, so a flood of junk never wakes the host.
_SO_ATTACH_FILTER, _SO_MEMINFO, _SK_MEMINFO_DROPS = 26, 55, 8
_BLOBCAP_FILTER = (
    (0x20, 0, 0, 8),            # ld  word [8]        the magic
    (0x15, 0, 3, 0x424C4243),   # jeq "BLBC"  else drop
    (0x30, 0, 0, 12),           # ldb [12]            the version
    (0x15, 0, 1, 1),            # jeq 1       else drop
    (0x06, 0, 0, 0xFFFFFFFF),   # ret: keep it whole
    (0x06, 0, 0, 0),            # ret: drop
)


def _attach_filter(sock: socket.socket, url: str) -> bool:
    """Attach `_BLOBCAP_FILTER`; False (said once) where the kernel cannot (not Linux)."""
    import ctypes

    code = b"".join(struct.pack("HBBI", *ins) for ins in _BLOBCAP_FILTER)
    buf = ctypes.create_string_buffer(code, len(code))   # the kernel copies it during the call
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, struct.pack("HL", len(_BLOBCAP_FILTER),
                                                                         ctypes.addressof(buf)))
    except (OSError, struct.error) as exc:
        logging.getLogger("hal.link").info("%s: no kernel filter (%s): every datagram reaches the host", url, exc)
        return False
    return True


def _set_rcvbuf(sock: socket.socket, want: int, url: str) -> int:
    """Ask for a `want`-byte receive buffer (a burst, or a flood of junk, waits there while the
    host works through it) -> what the kernel gave. Root may exceed net.core.rmem_max
    (SO_RCVBUFFORCE); anyone else is capped by it, which is said once."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    try:
        if force is None:
            raise PermissionError
        sock.setsockopt(socket.SOL_SOCKET, force, want)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
    got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2   # Linux reports twice the payload
    if got < want:
        logging.getLogger("hal.link").warning(
            "%s: receive buffer %d KiB, asked %d KiB: bursts beyond it are lost; raise it with `sysctl -w "
            "net.core.rmem_max=%d`", url, got >> 10, want >> 10, want)
    return got


class UdpReceiver:
    def __init__(self, url: str, host: str, port: int, rcvbuf: int, clock: Clock, filter: bool = True) -> None:
        self.url = url
        self.clock = clock
        self.stats = LinkStats()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.rcvbuf_bytes = _set_rcvbuf(self._sock, rcvbuf, url)
            self.filtered = filter and _attach_filter(self._sock, url)
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise DeviceError(f"{url}: cannot listen on {host}:{port} ({exc.strerror}); "
                              f"is another host already running there?") from exc
        self._sock.setblocking(False)

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()[:2]

    @property
    def kernel_dropped(self) -> int | None:
        """Datagrams the kernel dropped for this socket: refused by the filter (not blobcap) or
        the receive buffer full (the host fell behind). None where the kernel does not say."""
        try:
            info = self._sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 9 * 4)
            return struct.unpack_from("9I", info)[_SK_MEMINFO_DROPS]
        except (OSError, struct.error):
            return None

    def recv(self, timeout_s: float) -> tuple[bytes, int] | None:
        """The next datagram and its arrival time (ns, the receiver's clock), or None on timeout."""
        got = self.recv_from(timeout_s)
        return None if got is None else (got[0], got[1])

    def recv_from(self, timeout_s: float) -> tuple[bytes, int, str] | None:
        """As `recv`, plus the sender's address as "host:port" (to count bad datagrams per sender)."""
        try:
            data, addr = self._sock.recvfrom(65535)
        except BlockingIOError:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
            if not ready:
                return None
            try:
                data, addr = self._sock.recvfrom(65535)
            except BlockingIOError:
                return None
        t_received_ns = self.clock.now_ns()
        self.stats.received += 1
        return data, t_received_ns, f"{addr[0]}:{addr[1]}"

    def send_to(self, data: bytes, source: str) -> bool:
        """Send `data` back to a sender named as `recv_from` named it; False (counted) on failure."""
        host, _, port = source.rpartition(":")
        try:
            self._sock.sendto(data, (host.strip("[]"), int(port)))
        except (OSError, ValueError):
            self.stats.errors += 1
            return False
        self.stats.sent += 1
        return True

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "UdpReceiver":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _MemQueue:
    def __init__(self, depth: int) -> None:
        self.items: collections.deque[tuple[bytes, str]] = collections.deque()
        self.depth = depth
        self.cond = threading.Condition()
        self.dropped = 0

    def put(self, data: bytes, source: str) -> None:
        with self.cond:
            if len(self.items) >= self.depth:
                self.items.popleft()
                self.dropped += 1
            self.items.append((bytes(data), source))
            self.cond.notify()

    def get(self, timeout_s: float) -> tuple[bytes, str] | None:
        with self.cond:
            if not self.items:
                self.cond.wait(max(0.0, timeout_s))
            return self.items.popleft() if self.items else None


_MEM: dict[str, _MemQueue] = {}
_MEM_LOCK = threading.Lock()
_MEM_SENDERS = iter(range(1, 1 << 62))


def _mem_queue(name: str, depth: int) -> _MemQueue:
    with _MEM_LOCK:
        return _MEM.setdefault(name, _MemQueue(depth))


class MemSender:
    two_way = True

    def __init__(self, url: str, queue: _MemQueue, clock: Clock | None = None) -> None:
        self.url = url
        self.clock = clock or SystemClock()
        self.stats = LinkStats()
        self._q = queue
        with _MEM_LOCK:
            # Each sender is a source of its own (replies find it by this name).
            self.source = f"{url}#{next(_MEM_SENDERS)}"
        self._replies = _mem_queue(self.source, queue.depth)

    @property
    def errors(self) -> int:
        return self.stats.errors

    def send(self, data: bytes) -> bool:
        self._q.put(data, self.source)
        self.stats.sent += 1
        return True

    def recv(self, timeout_s: float) -> tuple[bytes, int] | None:
        """A reply sent to this sender, stamped on arrival, or None after `timeout_s`."""
        got = self._replies.get(timeout_s)
        if got is None:
            return None
        self.stats.received += 1
        return got[0], self.clock.now_ns()

    def close(self) -> None:
        with _MEM_LOCK:
            _MEM.pop(self.source, None)

    def __enter__(self) -> "MemSender":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MemReceiver:
    def __init__(self, url: str, queue: _MemQueue, clock: Clock) -> None:
        self.url = url
        self.clock = clock
        self.stats = LinkStats()
        self._q = queue
        self.address = (url, 0)

    def recv(self, timeout_s: float) -> tuple[bytes, int] | None:
        got = self.recv_from(timeout_s)
        return None if got is None else (got[0], got[1])

    def recv_from(self, timeout_s: float) -> tuple[bytes, int, str] | None:
        """As `recv`, plus the sender's name (its URL with a number: each sender is a source)."""
        got = self._q.get(timeout_s)
        if got is None:
            return None
        self.stats.received += 1
        self.stats.dropped = self._q.dropped
        return got[0], self.clock.now_ns(), got[1]

    def send_to(self, data: bytes, source: str) -> bool:
        """Send `data` to the sender named `source`; False if it is gone."""
        with _MEM_LOCK:
            queue = _MEM.get(source)
        if queue is None or "#" not in source:
            self.stats.errors += 1
            return False
        queue.put(data, self.url)
        self.stats.sent += 1
        return True

    def close(self) -> None:
        pass

    def __enter__(self) -> "MemReceiver":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FileSender:
    """Appends every datagram to a packet log (`hal.packetlog`): nothing dropped, nothing answers.

    Each record is stamped with `clock` at the send; the source is ``"file"``. The log is
    flushed every half second of that clock and at `close`, so a crash loses at most that.
    """

    two_way = False

    def __init__(self, url: str, path: str, fsync: bool, clock: Clock | None = None) -> None:
        import time

        from hal.packetlog import PacketLogWriter

        self.url = url
        self.path = path
        self.clock = clock or SystemClock()
        self.stats = LinkStats()
        try:
            stream = open(path, "wb")
        except OSError as exc:
            raise ConfigError(f"{url}: cannot write {path!r} ({exc.strerror or exc})") from exc
        self._writer = PacketLogWriter(stream, self.clock.now_ns(), time.time_ns(), fsync=fsync)

    @property
    def errors(self) -> int:
        return self.stats.errors

    def send(self, data: bytes) -> bool:
        now = self.clock.now_ns()
        self._writer.append_datagram(now, "file", data)
        self._writer.flush_if_due(now)
        if self._writer.failed is not None or self._writer.dropped:
            self.stats.errors += 1
            return False
        self.stats.sent += 1
        return True

    def close(self) -> None:
        self._writer.close()
        if self._writer.failed is not None:
            raise DeviceError(f"{self.url}: writing failed ({self._writer.failed}); is the disk full?")

    def __enter__(self) -> "FileSender":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


DatagramSender = UdpSender | MemSender | FileSender
DatagramReceiver = UdpReceiver | MemReceiver
SENDER_SCHEMES = {"udp": UDP_SEND, "mem": MEM, "file": FILE}


def open_sender(url: str, clock: Clock | None = None) -> DatagramSender:
    """A sender for ``udp://HOST:PORT``, ``mem://NAME`` or ``file://PATH``; `clock` stamps the
    replies it receives (and a file's records). Raises BadURL, DeviceError or ConfigError."""
    parsed = parse(url, SENDER_SCHEMES, kind="link")
    if parsed.scheme == "mem":
        return MemSender(url, _mem_queue(parsed.target, parsed["depth"]), clock)
    if parsed.scheme == "file":
        return FileSender(url, parsed.target, parsed["fsync"], clock)
    host, port = _host_port(url, parsed.target)
    if port == 0:
        raise BadURL(f"bad link URL {url!r}: a sender needs the host's port, not 0")
    return UdpSender(url, host, port, clock)


def open_receiver(url: str, clock: Clock | None = None) -> DatagramReceiver:
    """A receiver bound to ``udp://HOST:PORT`` or the queue ``mem://NAME``."""
    parsed = parse(url, {"udp": UDP_RECV, "mem": MEM}, kind="link")
    clock = clock or SystemClock()
    if parsed.scheme == "mem":
        return MemReceiver(url, _mem_queue(parsed.target, parsed["depth"]), clock)
    host, port = _host_port(url, parsed.target)
    return UdpReceiver(url, host, port, parsed["rcvbuf"], clock, parsed["filter"])


class SignedSender:
    """An edge's sender with the rig key (`hal.auth`): every datagram it sends is signed
    (`hal.wire.sign`), and a reply that the key does not vouch for is dropped and counted in
    `auth_failed` (by cause) instead of being returned: nobody but the host can answer the
    edge's clock sync or correct its labels. Everything else is the wrapped sender's."""

    def __init__(self, inner: DatagramSender, key: "RigKey") -> None:
        from hal import wire

        self._inner, self._key, self._wire = inner, key, wire
        self.auth_failed: dict[str, int] = {}

    def send(self, data: bytes) -> bool:
        return self._inner.send(self._wire.sign(data, self._key))

    def recv(self, timeout_s: float) -> tuple[bytes, int] | None:
        # One datagram per call, as the wrapped recv: a refused one makes this call return None
        # (the caller's loop calls again), so a flood of forgeries cannot hold it here.
        got = self._inner.recv(timeout_s)
        if got is None:
            return None
        try:
            self._wire.verify(got[0], self._key)
        except self._wire.AuthError as exc:
            self.auth_failed[exc.cause] = self.auth_failed.get(exc.cause, 0) + 1
            return None
        return got

    def __getattr__(self, name: str):
        return getattr(self._inner, name)

    def __enter__(self) -> "SignedSender":
        return self

    def __exit__(self, *exc: object) -> None:
        self._inner.close()
