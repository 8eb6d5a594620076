# SPDX-License-Identifier: MIT
"""The packet log: every datagram the host received, with its arrival time, append-only.

One module for both directions (DESIGN.md §2), pinned by a golden-bytes fixture
(``tests/fixtures/packet_log_v1.hex``). `host.recording.record` puts a log beside the rig and the host
settings to make a recording; an edge agent writes one through the ``file://`` link
(`hal.link`) when it processes a take offline for `blobcap-host process`. This module knows
only the bytes (it lives in `hal` because both sides write it).

What is logged is what reached `host.receiver.Receiver`, before decoding: the raw datagram bytes
(malformed ones too, so a replay counts them again), the arrival stamp the link gave it and the
sender's address; and a *tick* each time the live receiver polled its assembler between
datagrams (`Receiver.poll`), with the time it polled at. Grouping depends on both (a deadline
emission happens on a poll), so replaying the records in order, each at its time, repeats the
live grouping exactly.

Version 1, little-endian. A 32-byte header, then records back to back::

    off  size  field (header)
    ---  ----  -----------------------------------------------------------------------------
      0     4  magic b"BCLG"
      4     2  version (1)
      6     2  header size in bytes (32; a later version may append fields)
      8     8  t_start_ns       host CLOCK_MONOTONIC when the log was opened, int64
     16     8  t_start_unix_ns  the wall clock (Unix time, ns) at the same moment, int64, for people
     24     4  reserved, 0
     28     4  CRC-32 (zlib) of bytes 0..27

    off    size  field (one record; n = its length field)
    -----  ----  ---------------------------------------------------------------------------
      +0      4  n: bytes from +4 up to the CRC (12 + S + D), uint32
      +4      1  type: 1 = datagram, 2 = tick
      +5      1  S: length of the source address (0 for a tick)
      +6      2  reserved, 0
      +8      8  t_ns, int64, host CLOCK_MONOTONIC: a datagram's arrival stamp (the link's clock,
                 as passed to Receiver.handle); a tick's poll time
     +16      S  source address, UTF-8 ("host:port" for udp://, "?" when the link has none)
   +16+S      D  the datagram's bytes, as received (D = n − 12 − S; 0 for a tick)
    +4+n      4  CRC-32 (zlib) of bytes +0 .. +4+n (the length field included)

A record is 8 + n bytes: a tick 20, a six-blob datagram from "127.0.0.1:40000" 287. Records are
in the order the receiver saw them; times never run backwards by more than the link's stamping
jitter (the assembler clamps, and a replay feeds it the same values).

Reading (`read_log`, `decode_log`) checks the header and every record's length, type, sizes and
CRC. The *last* record may be torn (cut short by a crash, or complete in length but failing its
CRC because its bytes never reached the disk): it is dropped and reported as ``torn_bytes``. Any
other damage raises `WireError` saying at which byte offset; a log never half-parses.

Writing (`PacketLogWriter`) is buffered and clock-driven: `append_*` only encodes into memory
(no system call, so the real-time loop never waits on the disk), `flush` writes what is buffered
(and fsyncs), and `flush_if_due(now_ns)` does that once `flush_interval_ns` has passed since the
last flush. Whoever owns the writer calls `flush_if_due` often enough (`host.recording.record` does it
from a thread every 50 ms), so a crash loses at most the last `flush_interval_ns` of records
plus one write. The buffer is bounded (`max_buffer_bytes`): when the disk cannot keep up,
records are dropped and counted, never the capture stalled.
"""

from __future__ import annotations

import io
import logging
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from hal.errors import ConfigError, WireError

__all__ = ["MAGIC", "VERSION", "HEADER_SIZE", "TYPE_DATAGRAM", "TYPE_TICK", "Header", "Datagram", "Tick",
           "PacketLog", "encode_header", "decode_header", "encode_datagram", "encode_tick", "decode_log", "record_size",
           "iter_records", "read_log", "PacketLogWriter"]

logger = logging.getLogger(__name__)

MAGIC = b"BCLG"
VERSION = 1
TYPE_DATAGRAM = 1
TYPE_TICK = 2

_HEADER = struct.Struct("<4sHHqqI")       # without the CRC
_CRC = struct.Struct("<I")
_REC = struct.Struct("<IBBHq")            # n, type, S, reserved, t_ns
HEADER_SIZE = _HEADER.size + _CRC.size
_REC_FIXED = _REC.size - 4                # the part of n that every record has: 12
MAX_SOURCE = 255
MAX_DATA = 65535                          # the largest UDP payload
_MAX_N = _REC_FIXED + MAX_SOURCE + MAX_DATA

assert HEADER_SIZE == 32 and _REC.size == 16


@dataclass(frozen=True)
class Header:
    """t_start_ns: host CLOCK_MONOTONIC when the log was opened; t_start_unix_ns: wall clock then."""

    t_start_ns: int
    t_start_unix_ns: int
    version: int = VERSION


@dataclass(frozen=True, slots=True)
class Datagram:
    """One datagram as the receiver got it: arrival time (host ns), sender address, raw bytes."""

    t_ns: int
    source: str
    data: bytes


@dataclass(frozen=True, slots=True)
class Tick:
    """The live receiver polled its assembler at t_ns (host ns) between datagrams."""

    t_ns: int


Record = Datagram | Tick


@dataclass(frozen=True)
class PacketLog:
    """A decoded log: its header, its records in order, and the bytes of a torn last record dropped."""

    header: Header
    records: tuple[Record, ...]
    torn_bytes: int = 0


# -- encoding -------------------------------------------------------------------------------------


def encode_header(t_start_ns: int, t_start_unix_ns: int) -> bytes:
    try:
        body = _HEADER.pack(MAGIC, VERSION, HEADER_SIZE, int(t_start_ns), int(t_start_unix_ns), 0)
    except struct.error as exc:
        raise WireError(f"packet log header: a time does not fit in int64 ({exc})") from exc
    return body + _CRC.pack(zlib.crc32(body))


def _record(kind: int, t_ns: int, source: bytes, data: bytes) -> bytes:
    if len(source) > MAX_SOURCE:
        raise WireError(f"packet log record: source address of {len(source)} bytes, at most {MAX_SOURCE}")
    if len(data) > MAX_DATA:
        raise WireError(f"packet log record: datagram of {len(data)} bytes, at most {MAX_DATA}")
    try:
        head = _REC.pack(_REC_FIXED + len(source) + len(data), kind, len(source), 0, int(t_ns))
    except struct.error as exc:
        raise WireError(f"packet log record: time {t_ns!r} does not fit in int64 ({exc})") from exc
    body = head + source + data
    return body + _CRC.pack(zlib.crc32(body))


def record_size(record: "Record") -> int:
    """The bytes `record` takes in a log (length field, fixed part, source, data, CRC)."""
    if isinstance(record, Tick):
        return 8 + _REC_FIXED
    return 8 + _REC_FIXED + len(record.source.encode("utf-8", "replace")) + len(record.data)


def encode_datagram(t_ns: int, source: str, data: bytes) -> bytes:
    """The record for one received datagram (raises WireError if a field does not fit)."""
    return _record(TYPE_DATAGRAM, t_ns, source.encode("utf-8", "replace"), bytes(data))


def encode_tick(t_ns: int) -> bytes:
    """The record for one poll of the live assembler at `t_ns`."""
    return _record(TYPE_TICK, t_ns, b"", b"")


# -- decoding -------------------------------------------------------------------------------------


def decode_header(data: bytes) -> Header:
    """The header at the start of `data`. Raises WireError naming what is wrong."""
    if len(data) < HEADER_SIZE:
        raise WireError(f"packet log: {len(data)} bytes, shorter than the {HEADER_SIZE}-byte header")
    magic, version, size, t_start, t_unix, _reserved = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError(f"packet log: bad magic {magic!r}, not a blobcap packet log")
    if version != VERSION:
        raise WireError(f"packet log: version {version}, this host reads version {VERSION}")
    if size != HEADER_SIZE:
        raise WireError(f"packet log: header size {size}, version {VERSION} has {HEADER_SIZE}")
    (crc,) = _CRC.unpack_from(data, _HEADER.size)
    if zlib.crc32(memoryview(data)[:_HEADER.size]) != crc:
        raise WireError("packet log: bad header checksum")
    return Header(t_start, t_unix, version)


def _parse(buf: bytes | memoryview, offset: int) -> Record:
    """One complete record (`buf` holds exactly its 8 + n bytes). Raises WireError."""
    n, kind, s, _reserved, t_ns = _REC.unpack_from(buf, 0)
    (crc,) = _CRC.unpack_from(buf, 4 + n)
    if zlib.crc32(memoryview(buf)[:4 + n]) != crc:
        raise WireError(f"packet log: bad checksum in the record at byte {offset}")
    if kind == TYPE_TICK:
        if n != _REC_FIXED:
            raise WireError(f"packet log: a tick of {n} bytes at byte {offset} (ticks have {_REC_FIXED})")
        return Tick(t_ns)
    if kind == TYPE_DATAGRAM:
        if _REC_FIXED + s > n:
            raise WireError(f"packet log: source longer than its record at byte {offset}")
        start = _REC.size
        source = bytes(buf[start:start + s]).decode("utf-8", "replace")
        return Datagram(t_ns, source, bytes(buf[start + s:4 + n]))
    raise WireError(f"packet log: unknown record type {kind} at byte {offset}")


def _length(prefix: bytes, offset: int) -> int:
    (n,) = struct.unpack_from("<I", prefix, 0)
    if not _REC_FIXED <= n <= _MAX_N:
        raise WireError(f"packet log: impossible record length {n} at byte {offset}")
    return n


def iter_records(stream: BinaryIO, torn: list[int] | None = None) -> Iterator[Record]:
    """Records from a binary stream positioned just after the header, lazily (a log can be
    large). A torn last record ends the iteration; its byte count is appended to `torn`."""
    offset = HEADER_SIZE
    while True:
        prefix = stream.read(4)
        if not prefix:
            return
        if len(prefix) < 4:
            if torn is not None:
                torn.append(len(prefix))
            return
        n = _length(prefix, offset)
        rest = stream.read(n + 4)
        if len(rest) < n + 4:
            if torn is not None:
                torn.append(4 + len(rest))
            return
        try:
            record = _parse(prefix + rest, offset)
        except WireError:
            if stream.read(1):
                raise
            # The last record, complete in length but not in content: its bytes never reached
            # the disk (a crash after the file grew). Torn, like a short one.
            if torn is not None:
                torn.append(8 + n)
            return
        offset += 8 + n
        yield record


def decode_log(data: bytes) -> PacketLog:
    """A whole log in memory -> PacketLog. Raises WireError for anything but a torn last record."""
    header = decode_header(data)
    torn: list[int] = []
    records = tuple(iter_records(io.BytesIO(data[HEADER_SIZE:]), torn))
    return PacketLog(header, records, sum(torn))


def read_log(path: str | Path) -> PacketLog:
    """Read a log file. Missing or damaged: ConfigError naming the file and what is wrong."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"packet log {p}: not found; give the folder of a recording (blobcap-host run "
                          "--record DIR)") from None
    except OSError as exc:
        raise ConfigError(f"packet log {p}: cannot read it ({exc.strerror})") from exc
    try:
        log = decode_log(data)
    except WireError as exc:
        raise ConfigError(f"packet log {p}: {exc}") from exc
    if log.torn_bytes:
        logger.warning("packet log %s: its last record is torn (%d bytes, a crash while recording): ignored", p,
                       log.torn_bytes)
    return log


# -- writing --------------------------------------------------------------------------------------


class PacketLogWriter:
    """Buffered, clock-driven writer of one log (module docstring: flush policy).

    stream: a binary file opened for writing at its start (the header is written at once).
    t_start_ns / t_start_unix_ns: for the header. flush_interval_ns: the longest a record waits in
    memory (the crash-loss bound). fsync: also push each flush to the disk (survives an OS crash,
    not only a process crash). Thread-safe: `append_*` from the real-time thread, `flush*` from
    another; an append never waits for a write.
    """

    def __init__(self, stream: BinaryIO, t_start_ns: int, t_start_unix_ns: int, *,
                 flush_interval_ns: int = 500_000_000, fsync: bool = True,
                 max_buffer_bytes: int = 64 << 20) -> None:
        if flush_interval_ns <= 0:
            raise ValueError(f"flush_interval_ns must be > 0, not {flush_interval_ns}")
        self.stream = stream
        self.flush_interval_ns = int(flush_interval_ns)
        self.fsync = fsync
        self.max_buffer_bytes = int(max_buffer_bytes)
        self._buf = bytearray(encode_header(t_start_ns, t_start_unix_ns))
        self._lock = threading.Lock()          # guards the buffer and the counters
        self._io_lock = threading.Lock()       # one write at a time, in order
        self._last_flush_ns = int(t_start_ns)
        self.records = 0
        self.dropped = 0
        self.bytes_written = 0
        self.failed: OSError | None = None
        self.flush()

    def append_datagram(self, t_ns: int, source: str, data: bytes) -> None:
        self._append(encode_datagram(t_ns, source, data))

    def append_tick(self, t_ns: int) -> None:
        self._append(encode_tick(t_ns))

    def _append(self, record: bytes) -> None:
        with self._lock:
            if self.failed is not None or len(self._buf) + len(record) > self.max_buffer_bytes:
                if self.dropped == 0:
                    logger.warning("packet log: %s; records are dropped from now on",
                                   f"cannot write ({self.failed})" if self.failed else "the disk is not keeping up")
                self.dropped += 1
                return
            self._buf += record
            self.records += 1

    @property
    def pending_bytes(self) -> int:
        with self._lock:
            return len(self._buf)

    def due(self, now_ns: int) -> bool:
        """Whether `flush_if_due(now_ns)` would write."""
        return int(now_ns) - self._last_flush_ns >= self.flush_interval_ns

    def flush_if_due(self, now_ns: int) -> bool:
        """Flush if `flush_interval_ns` has passed since the last flush. True if it flushed."""
        if not self.due(now_ns):
            return False
        self._last_flush_ns = int(now_ns)
        self.flush()
        return True

    def flush(self) -> None:
        """Write what is buffered (and fsync). A write error is logged once and stops the log."""
        with self._io_lock:
            with self._lock:
                chunk, self._buf = self._buf, bytearray()
            if not chunk or self.failed is not None:
                return
            try:
                self.stream.write(chunk)
                self.stream.flush()
                if self.fsync:
                    try:
                        os.fsync(self.stream.fileno())
                    except (AttributeError, io.UnsupportedOperation):
                        pass  # an in-memory stream in a test: nothing to sync
                self.bytes_written += len(chunk)
            except OSError as exc:
                logger.error("packet log: write failed (%s); the recording stops here, the capture goes on", exc)
                with self._lock:
                    self.failed = exc

    def close(self) -> None:
        self.flush()
        self.stream.close()
