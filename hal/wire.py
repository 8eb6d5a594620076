# SPDX-License-Identifier: MIT
"""The blob packet: what an edge agent sends the host, once per processed frame, in one datagram.

Version 1, fixed little-endian layout. A packet is a 56-byte header, ``blob_count`` 32-byte blob
records, a CRC-32 and an optional authentication tag::

    off  size  field
    ---  ----  -----------------------------------------------------------------------------
      0     4  magic b"BLBC"
      4     1  version (1)
      5     1  message type (1 = blobs)
      6     2  flags (bit 0: the camera reported a damaged frame; bit 1: frames were lost
               before this one; bit 2: capture time is arrival time, not the device's stamp)
      8     2  camera id
     10     2  blob count (at most MAX_BLOBS)
     12     4  frame sequence number (the camera's; gaps are frames the edge lost or dropped)
     16     8  packet counter (strictly increasing per sender: loss, reordering, and the
               replay window of a later authenticated version)
     24     8  t_capture_ns    exposure instant, the edge's CLOCK_MONOTONIC, int64
     32     8  t_processed_ns  2DPM finished, same clock
     40     8  t_sent_ns       handed to the socket, same clock
     48     2  image width px  the calibrated image size the centroids refer to
     50     2  image height px
     52     1  auth tag length in bytes (0: none; 16: signed with the rig key, `sign`)
     53     1  key id (0 when unauthenticated; else the rig key's id, `hal.auth.RigKey.key_id`)
     54     2  reserved, 0
     56  32·n  blobs, each:
               +0  1  blob id (index in BLOB_NAMES: head, left_hand, right_hand,
                      left_foot, right_foot, torso)
               +1  1  status (0 lost, 1 tracked, 2 reinitialised)
               +2  2  reserved, 0
               +4  4  x px, float32   centroid, pixels of the calibrated image,
               +8  4  y px, float32   (0, 0) = centre of the top-left pixel, distorted
              +12  4  n_px, uint32    pixels assigned to the blob in its search range (Ns)
              +16  4  reliability R, uint32 (paper eq. 4: Ns when Ns ≥ Nmin, else 0)
              +20  4  sxx px², float32  second central moments of the blob's pixels,
              +24  4  sxy px², float32  in calibrated pixels
              +28  4  syy px², float32
    56+32n  4  CRC-32 (zlib) of every byte before it
    60+32n  t  authentication tag (t = auth tag length) over every byte before it: keyed
               BLAKE2s truncated to 16 bytes (`hal.auth`)

With six blobs a packet is 252 bytes (268 with a 16-byte tag), far below the 1200-byte cap that
keeps datagrams clear of IP fragmentation. Decoding checks length, magic, version, type, counts,
CRC, ids, statuses and that every float is finite, and raises `WireError` saying which; it never
returns a half-parsed packet.

Counter (authenticated rigs and every edge since the rig key): the high 32 bits are the edge
process's epoch (`hal.auth.epoch_from_wall`, 10 ms ticks of the wall clock at its start), the low
32 count its packets from 0; so a restarted edge's counters are newer than any of its last run.

Besides the blob packet, four small messages share the magic, version, type, flags and camera
id at the same offsets, so one datagram socket carries all of them (`peek_type`,
`decode_message`). Their bytes 10 and 11 are the auth tag length and key id (as the blob
packet's 52 and 53), and a signed one ends with the tag after its CRC, like the blob packet. Clock sync is NTP's four timestamps (hal.md §3.2): the edge sends a request
stamped t0 on its clock, the host stamps its arrival t1 and its reply's departure t2 on the
host clock, the edge stamps the reply's arrival t3. Each request also carries the edge's current
model of the two clocks (`hal.clocksync.ClockModel`), which is what the host converts capture
times with, and, for replayed takes, a request to place the take on the host's shared timeline::

    SYNC REQUEST (type 2, edge -> host), 88 bytes
      0  10  magic, version, type, flags (0), camera id: as above
     10   2  auth tag length, key id
     12   4  epoch: random per edge process start (a restart is a new epoch)
     16   4  exchange number, counting from 0 in each epoch
     20   4  reserved, 0
     24   8  t0_ns: the edge's CLOCK_MONOTONIC just before sending, int64
     32   8  model offset_ns: host minus edge clock at the model's reference instant, int64
     40   8  model t_ref_ns: that reference instant, edge clock, int64
     48   8  model drift: d(host - edge)/d(edge), float64 (1e-6 = 1 ppm)
     56   4  model uncertainty_ns, uint32 (0xFFFFFFFF: unknown)
     60   4  model rtt_ns: the best round trip among the samples used, uint32
     64   2  samples the model was fitted to, uint16
     66   1  model state: 0 none yet, 1 offset only, 2 offset and drift
     67   1  reserved, 0
     68   8  timeline domain, uint64 (0: no request): the clock a replayed take was recorded on
     76   8  timeline first_ns, int64: the take's first recorded instant on that clock
     84   4  CRC-32 of bytes 0..83

    SYNC REPLY (type 3, host -> edge), 84 bytes
      0  10  magic, version, type, flags (0), camera id (the request's)
     10   2  auth tag length, key id
     12   4  epoch, echoed
     16   4  exchange number, echoed
     20   8  host clock id, uint64: names the host's CLOCK_MONOTONIC (its boot and time
             namespace); when it changes the edge starts its estimate again
     28   8  t0_ns, echoed
     36   8  t1_ns: the host clock when the request arrived, int64
     44   8  t2_ns: the host clock just before this reply was sent, int64
     52   8  timeline domain, echoed
     60   8  anchor rec_ns, int64: the recorded instant on that domain that plays ...
     68   8  anchor host_ns, int64: ... at this host instant
     76   1  timeline state: 0 no request, 1 pending (the host waits for the rig's other
             cameras), 2 set (the anchor is valid)
     77   3  reserved, 0
     80   4  CRC-32 of bytes 0..79

    END OF STREAM (type 4, edge -> host), 48 bytes: this camera sends no more frames
      0  10  magic, version, type, flags (0), camera id
     10   2  auth tag length, key id
     12   4  epoch
     16   8  counter: the blob packets this edge sent (the next packet's counter)
     24   4  the last frame's seq
     28   4  frames processed
     32   8  the last frame's t_capture_ns, edge clock (0: no frame)
     40   1  why: 1 the source ended, 2 stopped, 3 the frame count was reached, 4 failed
     41   3  reserved, 0
     44   4  CRC-32 of bytes 0..43
    The edge sends it three times (UDP may lose one); the host acts on the first.

    CORRECTION (type 5, host -> edge), 44 bytes: what the host, from every view, knows better
      0  10  magic, version, type, flags (0), camera id
     10   2  auth tag length, key id
     12   4  epoch: the edge process it is for (its sync epoch); another epoch ignores it
     16   4  sequence: the host's correction number for this camera (newer wins)
     20   1  what: bit 0 swap the hands' names, bit 1 swap the feet's, bit 2 view_deg is valid
     21   3  reserved, 0
     24   8  t_capture_ns, edge clock: the frame whose labels the host found crossed
     32   4  view_deg, float32: where this camera stands as the subject now faces it
     36   4  reserved, 0
     40   4  CRC-32 of bytes 0..39

Types 6, 7 and 8 (the console's set-up requests, the edge's replies and its preview slices)
share this header too; their layout is in `hal.setupwire`, which `decode_message` hands them to.
"""

from __future__ import annotations

import enum
import math
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

from hal.clock import ClockModel
from hal.auth import TAG_SIZE, RigKey
from hal.errors import WireError

BLOB_NAMES: tuple[str, ...] = ("head", "left_hand", "right_hand", "left_foot", "right_foot", "torso")

MAGIC = b"BLBC"
VERSION = 1
MSG_BLOBS = 1
MSG_SYNC_REQUEST = 2
MSG_SYNC_REPLY = 3
MSG_END_OF_STREAM = 4
MSG_CORRECTION = 5
MSG_SETUP, MSG_SETUP_REPLY, MSG_PREVIEW = 6, 7, 8    # hal.setupwire: the console's set-up of an edge
MESSAGE_TYPES = (MSG_BLOBS, MSG_SYNC_REQUEST, MSG_SYNC_REPLY, MSG_END_OF_STREAM, MSG_CORRECTION, MSG_SETUP,
                 MSG_SETUP_REPLY, MSG_PREVIEW)
MAX_DATAGRAM = 1200

FLAG_DAMAGED_FRAME = 0x1
FLAG_FRAMES_LOST = 0x2
FLAG_ARRIVAL_TIME = 0x4

_HEADER = struct.Struct("<4sBBHHHIQqqqHHBBH")
_BLOB = struct.Struct("<BBHffIIfff")
_CRC = struct.Struct("<I")
HEADER_SIZE = _HEADER.size
BLOB_SIZE = _BLOB.size
MAX_AUTH_TAG = 32
MAX_BLOBS = (MAX_DATAGRAM - HEADER_SIZE - _CRC.size - MAX_AUTH_TAG) // BLOB_SIZE

assert HEADER_SIZE == 56 and BLOB_SIZE == 32


class Status(enum.IntEnum):
    """A blob's tracking status in this frame."""

    LOST = 0           # not found: reliability 0, position is the last known one
    TRACKED = 1        # followed from the previous frame
    REINITIALISED = 2  # found again by the start-up heuristics (identity re-decided)


@dataclass(frozen=True)
class Blob:
    """One 2-D blob as the edge reports it, in pixels of the calibrated image.

    x_px, y_px: centroid. n_px: pixels assigned to it (Ns). reliability: R of paper eq. 4.
    sxx, sxy, syy: second central moments (px²) of its pixels, the 2×2 [[sxx, sxy], [sxy, syy]].
    """

    id: int
    status: Status
    x_px: float
    y_px: float
    n_px: int
    reliability: int
    sxx: float = 0.0
    sxy: float = 0.0
    syy: float = 0.0

    @property
    def name(self) -> str:
        return BLOB_NAMES[self.id]


@dataclass(frozen=True)
class BlobPacket:
    """One camera's blobs for one frame, with the stage timestamps (edge CLOCK_MONOTONIC ns)."""

    camera_id: int
    seq: int
    counter: int
    t_capture_ns: int
    t_processed_ns: int
    t_sent_ns: int
    width: int
    height: int
    blobs: tuple[Blob, ...]
    flags: int = 0
    auth_tag: bytes = field(default=b"", repr=False)
    key_id: int = 0


def encode(packet: BlobPacket) -> bytes:
    """The datagram for `packet` (raises WireError if a field does not fit its slot)."""
    n = len(packet.blobs)
    if n > MAX_BLOBS:
        raise WireError(f"blob packet: {n} blobs, at most {MAX_BLOBS} fit in one datagram")
    if len(packet.auth_tag) > MAX_AUTH_TAG:
        raise WireError(f"blob packet: auth tag of {len(packet.auth_tag)} bytes, at most {MAX_AUTH_TAG}")
    try:
        parts = [_HEADER.pack(MAGIC, VERSION, MSG_BLOBS, packet.flags, packet.camera_id, n, packet.seq,
                              packet.counter, packet.t_capture_ns, packet.t_processed_ns, packet.t_sent_ns,
                              packet.width, packet.height, len(packet.auth_tag), packet.key_id, 0)]
        for b in packet.blobs:
            parts.append(_BLOB.pack(b.id, int(b.status), 0, b.x_px, b.y_px, b.n_px, b.reliability,
                                    b.sxx, b.sxy, b.syy))
    except struct.error as exc:
        raise WireError(f"blob packet from camera {packet.camera_id}: a field is out of range ({exc})") from exc
    body = b"".join(parts)
    return body + _CRC.pack(zlib.crc32(body)) + packet.auth_tag


def decode(data: bytes) -> BlobPacket:
    """Parse one datagram. Raises WireError naming what is wrong; never half-parses."""
    size = len(data)
    if size > MAX_DATAGRAM:
        raise WireError(f"blob packet: {size} bytes, more than the {MAX_DATAGRAM}-byte maximum")
    if size < HEADER_SIZE + _CRC.size:
        raise WireError(f"blob packet: truncated, {size} bytes is shorter than a header")
    (magic, version, msg_type, flags, camera_id, n, seq, counter, t_capture_ns, t_processed_ns, t_sent_ns,
     width, height, tag_len, key_id, _reserved) = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError(f"blob packet: bad magic {magic!r}, not a blobcap packet")
    if version != VERSION:
        raise WireError(f"blob packet: version {version}, this host reads version {VERSION}; upgrade the older side")
    if msg_type != MSG_BLOBS:
        if msg_type in MESSAGE_TYPES:
            raise WireError(f"blob packet: message type {msg_type} is not a blob packet (decode_message reads it)")
        raise WireError(f"blob packet: unknown message type {msg_type}")
    if n > MAX_BLOBS or tag_len > MAX_AUTH_TAG:
        raise WireError(f"blob packet: header claims {n} blobs and a {tag_len}-byte tag, more than fit")
    crc_at = HEADER_SIZE + n * BLOB_SIZE
    expected = crc_at + _CRC.size + tag_len
    if size != expected:
        kind = "truncated" if size < expected else "oversized"
        raise WireError(f"blob packet: {kind}, {size} bytes where the header implies {expected}")
    (crc,) = _CRC.unpack_from(data, crc_at)
    if zlib.crc32(memoryview(data)[:crc_at]) != crc:
        raise WireError(f"blob packet from camera {camera_id}: bad checksum")
    blobs = []
    seen = set()
    for k in range(n):
        bid, status, _r, x, y, n_px, rel, sxx, sxy, syy = _BLOB.unpack_from(data, HEADER_SIZE + k * BLOB_SIZE)
        if bid >= len(BLOB_NAMES) or bid in seen:
            raise WireError(f"blob packet from camera {camera_id}: bad or repeated blob id {bid}")
        if status > Status.REINITIALISED:
            raise WireError(f"blob packet from camera {camera_id}: bad status {status} for {BLOB_NAMES[bid]}")
        if not all(math.isfinite(v) for v in (x, y, sxx, sxy, syy)):
            raise WireError(f"blob packet from camera {camera_id}: non-finite value in {BLOB_NAMES[bid]}")
        seen.add(bid)
        blobs.append(Blob(bid, Status(status), x, y, n_px, rel, sxx, sxy, syy))
    return BlobPacket(camera_id=camera_id, seq=seq, counter=counter, t_capture_ns=t_capture_ns,
                      t_processed_ns=t_processed_ns, t_sent_ns=t_sent_ns, width=width, height=height,
                      blobs=tuple(blobs), flags=flags, auth_tag=bytes(data[crc_at + _CRC.size:]), key_id=key_id)


# -- clock sync and end of stream ---------------------------------------------------------------------

_SYNC_REQUEST = struct.Struct("<4sBBHHBBIIIqqqdIIHBBQq")
_SYNC_REPLY = struct.Struct("<4sBBHHBBIIQqqqQqqBBH")
_END = struct.Struct("<4sBBHHBBIQIIqBBH")
_CORRECTION = struct.Struct("<4sBBHHBBIIBBHqfI")
SYNC_REQUEST_SIZE = _SYNC_REQUEST.size + _CRC.size
CORRECTION_SIZE = _CORRECTION.size + _CRC.size
SYNC_REPLY_SIZE = _SYNC_REPLY.size + _CRC.size
END_OF_STREAM_SIZE = _END.size + _CRC.size
UNKNOWN_NS = 0xFFFFFFFF

assert (SYNC_REQUEST_SIZE, SYNC_REPLY_SIZE, END_OF_STREAM_SIZE, CORRECTION_SIZE) == (88, 84, 48, 44)

SWAP_HANDS, SWAP_FEET, VIEW_VALID = 0x1, 0x2, 0x4


class TimelineState(enum.IntEnum):
    """Where the host is with placing a replayed take on its shared timeline."""

    NONE = 0       # no request (or, in a request, nothing asked)
    PENDING = 1    # the host is waiting for the rig's other cameras before it starts the timeline
    SET = 2        # the anchor is valid


class EndReason(enum.IntEnum):
    """Why an edge stopped sending frames."""

    SOURCE_ENDED = 1
    STOPPED = 2
    FRAMES = 3
    FAILED = 4


@dataclass(frozen=True)
class SyncRequest:
    """An edge's clock-sync request (module docstring): t0_ns on the edge clock, the edge's
    current clock model, and optionally a timeline request (domain != 0) for a replayed take."""

    camera_id: int
    epoch: int
    exchange: int
    t0_ns: int
    model: ClockModel = ClockModel()
    timeline_domain: int = 0
    timeline_first_ns: int = 0


@dataclass(frozen=True)
class SyncReply:
    """The host's answer: t0 echoed, t1/t2 on the host clock, and the timeline's state for the
    domain asked about (anchor: `anchor_rec_ns` on the domain plays at host `anchor_host_ns`)."""

    camera_id: int
    epoch: int
    exchange: int
    host_clock_id: int
    t0_ns: int
    t1_ns: int
    t2_ns: int
    timeline_domain: int = 0
    anchor_rec_ns: int = 0
    anchor_host_ns: int = 0
    timeline: TimelineState = TimelineState.NONE


@dataclass(frozen=True)
class EndOfStream:
    """An edge's last word: it sent `counter` blob packets, the last of frame `last_seq`."""

    camera_id: int
    epoch: int
    counter: int
    last_seq: int
    frames: int
    t_last_capture_ns: int
    reason: EndReason


@dataclass(frozen=True)
class Correction:
    """The host's correction for one edge: swap its hands' (feet's) names (`swap_hands`,
    `swap_feet`, as found crossed in the frame captured at `t_capture_ns`), and where the camera
    now stands as the subject faces (`view_deg`, None: not known)."""

    camera_id: int
    epoch: int
    sequence: int
    swap_hands: bool = False
    swap_feet: bool = False
    t_capture_ns: int = 0
    view_deg: float | None = None


Message = BlobPacket | SyncRequest | SyncReply | EndOfStream | Correction | Any   # Any: hal.setupwire's three


def _u32_ns(value: int) -> int:
    return UNKNOWN_NS if value < 0 or value >= UNKNOWN_NS else int(value)


def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def encode_message(message: Message) -> bytes:
    """The datagram for any message (raises WireError if a field does not fit its slot)."""
    if isinstance(message, BlobPacket):
        return encode(message)
    try:
        if isinstance(message, SyncRequest):
            m = message.model
            return _seal(_SYNC_REQUEST.pack(
                MAGIC, VERSION, MSG_SYNC_REQUEST, 0, message.camera_id, 0, 0, message.epoch, message.exchange, 0,
                message.t0_ns, m.offset_ns, m.t_ref_ns, m.drift, _u32_ns(m.uncertainty_ns), _u32_ns(m.rtt_ns),
                min(m.samples, 0xFFFF), int(m.state), 0, message.timeline_domain, message.timeline_first_ns))
        if isinstance(message, SyncReply):
            return _seal(_SYNC_REPLY.pack(
                MAGIC, VERSION, MSG_SYNC_REPLY, 0, message.camera_id, 0, 0, message.epoch, message.exchange,
                message.host_clock_id, message.t0_ns, message.t1_ns, message.t2_ns, message.timeline_domain,
                message.anchor_rec_ns, message.anchor_host_ns, int(message.timeline), 0, 0))
        if isinstance(message, Correction):
            what = (SWAP_HANDS if message.swap_hands else 0) | (SWAP_FEET if message.swap_feet else 0) | (
                VIEW_VALID if message.view_deg is not None else 0)
            return _seal(_CORRECTION.pack(
                MAGIC, VERSION, MSG_CORRECTION, 0, message.camera_id, 0, 0, message.epoch, message.sequence, what, 0, 0,
                message.t_capture_ns, 0.0 if message.view_deg is None else float(message.view_deg), 0))
        if isinstance(message, EndOfStream):
            return _seal(_END.pack(
                MAGIC, VERSION, MSG_END_OF_STREAM, 0, message.camera_id, 0, 0, message.epoch, message.counter,
                message.last_seq & 0xFFFFFFFF, message.frames & 0xFFFFFFFF, message.t_last_capture_ns,
                int(message.reason), 0, 0))
    except struct.error as exc:
        raise WireError(f"{type(message).__name__} from camera {getattr(message, 'camera_id', '?')}: "
                        f"a field is out of range ({exc})") from exc
    if type(message).__module__ == "hal.setupwire":
        from hal import setupwire

        return setupwire.encode(message)
    raise TypeError(f"not a blobcap message: {message!r}")


def peek_type(data: bytes) -> int | None:
    """The message type of a datagram that starts like a blobcap message, else None (no checks
    beyond magic and version: `decode_message` does them)."""
    if len(data) < 6 or data[:4] != MAGIC or data[4] != VERSION:
        return None
    return data[5]


def _checked(data: bytes, struct_: struct.Struct, what: str) -> tuple:
    size = len(data)
    tag_len = data[_TAG_LEN_AT] if size > _TAG_LEN_AT else 0
    if tag_len > MAX_AUTH_TAG:
        raise WireError(f"{what}: header claims a {tag_len}-byte tag, more than fit")
    expected = struct_.size + _CRC.size + tag_len
    if size != expected:
        kind = "truncated" if size < expected else "oversized"
        raise WireError(f"{what}: {kind}, {size} bytes where it has {expected}")
    (crc,) = _CRC.unpack_from(data, struct_.size)
    fields = struct_.unpack_from(data, 0)
    if zlib.crc32(memoryview(data)[:struct_.size]) != crc:
        raise WireError(f"{what} from camera {fields[4]}: bad checksum")
    return fields


# -- authentication (hal.auth: the key; here: where its tag and id sit) -----------------------------

class AuthError(WireError):
    """A datagram the rig key does not vouch for. cause: "unsigned" (no tag), "wrong key" (another
    key's id), "bad tag" (forged or damaged), "malformed" (not even a message to check)."""

    def __init__(self, message: str, cause: str) -> None:
        super().__init__(message)
        self.cause = cause


AUTH_CAUSES = ("unsigned", "wrong key", "bad tag", "malformed")
_TAG_LEN_AT = 10                 # every message but the blob packet: tag length, key id at 10, 11
_BLOB_TAG_LEN_AT = 52            # the blob packet: at 52, 53 (its bytes 10..11 are the blob count)
_SETUP_MIN_SIZE = 24 + _CRC.size      # hal.setupwire's header and CRC, with no payload
_MIN_MESSAGE = min(CORRECTION_SIZE, END_OF_STREAM_SIZE, SYNC_REPLY_SIZE, SYNC_REQUEST_SIZE, HEADER_SIZE + _CRC.size,
                   _SETUP_MIN_SIZE)


def _auth_at(data: bytes | bytearray) -> int:
    kind = data[5]
    if kind == MSG_BLOBS:
        return _BLOB_TAG_LEN_AT
    if kind in MESSAGE_TYPES:
        return _TAG_LEN_AT
    raise WireError(f"blobcap message: unknown message type {kind}")


def sign(data: bytes, key: RigKey) -> bytes:
    """An unsigned datagram (`encode`, `encode_message`) -> the same message signed with `key`:
    its header says a TAG_SIZE-byte tag and the key's id, its CRC is recomputed over that, and
    the tag over every byte before it is appended. Raises WireError for what is not an unsigned
    blobcap message."""
    if len(data) < _MIN_MESSAGE or data[:4] != MAGIC or data[4] != VERSION:
        raise WireError("sign: not a blobcap message")
    at = _auth_at(data)
    if data[at]:
        raise WireError("sign: the message is already signed")
    buf = bytearray(data)
    buf[at], buf[at + 1] = TAG_SIZE, key.key_id
    crc_at = len(buf) - _CRC.size
    _CRC.pack_into(buf, crc_at, zlib.crc32(memoryview(buf)[:crc_at]))
    if len(buf) + TAG_SIZE > MAX_DATAGRAM:
        raise WireError(f"sign: a signed message would exceed {MAX_DATAGRAM} bytes")
    return bytes(buf) + key.tag(buf)


def verify(data: bytes, key: RigKey) -> None:
    """Raise AuthError unless `data` is a message signed with `key` (its cheapest checks first:
    size, magic, the header's tag length and key id, then the tag). The message itself (CRC,
    fields) is checked by `decode_message` afterwards."""
    size = len(data)
    if size < _MIN_MESSAGE or size > MAX_DATAGRAM or data[:4] != MAGIC or data[4] != VERSION:
        raise AuthError("not a blobcap message of this version", "malformed")
    try:
        at = _auth_at(data)
    except WireError as exc:
        raise AuthError(str(exc), "malformed") from None
    tag_len, key_id = data[at], data[at + 1]
    if tag_len == 0:
        raise AuthError("unsigned: this host requires the rig key (give the edge --key FILE)", "unsigned")
    if size < _MIN_MESSAGE + TAG_SIZE:
        raise AuthError(f"{size} bytes: too short for a signed message", "malformed")
    if key_id != key.key_id or tag_len != TAG_SIZE:
        raise AuthError(f"signed with key id {key_id}, this host has key id {key.key_id}: another rig's key "
                        f"(copy this rig's key file to the edge)", "wrong key")
    if not key.check(memoryview(data)[:size - TAG_SIZE], data[size - TAG_SIZE:]):
        raise AuthError("bad tag: forged, or damaged in transit", "bad tag")


def decode_message(data: bytes) -> Message:
    """Parse a datagram of any type. Raises WireError naming what is wrong; never half-parses."""
    if len(data) > MAX_DATAGRAM:
        raise WireError(f"blobcap message: {len(data)} bytes, more than the {MAX_DATAGRAM}-byte maximum")
    if len(data) < 6:
        raise WireError(f"blobcap message: truncated, {len(data)} bytes")
    if data[:4] != MAGIC:
        raise WireError(f"blobcap message: bad magic {bytes(data[:4])!r}, not a blobcap packet")
    if data[4] != VERSION:
        raise WireError(f"blobcap message: version {data[4]}, this side reads version {VERSION}; "
                        f"upgrade the older side")
    kind = data[5]
    if kind == MSG_BLOBS:
        return decode(data)
    if kind == MSG_SYNC_REQUEST:
        (_m, _v, _t, _f, cam, _tl, _kid, epoch, exchange, _r2, t0, offset, t_ref, drift, unc, rtt, samples, state, _r3,
         domain, first) = _checked(data, _SYNC_REQUEST, "sync request")
        if state > 2 or not math.isfinite(drift) or abs(drift) > 0.01:
            raise WireError(f"sync request from camera {cam}: bad clock model (state {state}, drift {drift!r})")
        model = ClockModel(offset_ns=offset, t_ref_ns=t_ref, drift=drift, uncertainty_ns=-1 if unc == UNKNOWN_NS
                           else unc, rtt_ns=-1 if rtt == UNKNOWN_NS else rtt, samples=samples, state=state)
        return SyncRequest(cam, epoch, exchange, t0, model, domain, first)
    if kind == MSG_SYNC_REPLY:
        (_m, _v, _t, _f, cam, _tl, _kid, epoch, exchange, clock_id, t0, t1, t2, domain, a_rec, a_host, state, _r2,
         _r3) = _checked(data, _SYNC_REPLY, "sync reply")
        if state > TimelineState.SET:
            raise WireError(f"sync reply for camera {cam}: bad timeline state {state}")
        return SyncReply(cam, epoch, exchange, clock_id, t0, t1, t2, domain, a_rec, a_host, TimelineState(state))
    if kind == MSG_END_OF_STREAM:
        (_m, _v, _t, _f, cam, _tl, _kid, epoch, counter, last_seq, frames, t_last, reason, _r2,
         _r3) = _checked(data, _END, "end of stream")
        if reason not in EndReason._value2member_map_:
            raise WireError(f"end of stream from camera {cam}: bad reason {reason}")
        return EndOfStream(cam, epoch, counter, last_seq, frames, t_last, EndReason(reason))
    if kind == MSG_CORRECTION:
        (_m, _v, _t, _f, cam, _tl, _kid, epoch, sequence, what, _r2, _r3, t_cap, view, _r4) = _checked(
            data, _CORRECTION, "correction")
        if what & ~(SWAP_HANDS | SWAP_FEET | VIEW_VALID):
            raise WireError(f"correction for camera {cam}: unknown bits in {what:#x}")
        if what & VIEW_VALID and not (math.isfinite(view) and -180.0 <= view <= 180.0):
            raise WireError(f"correction for camera {cam}: view_deg {view!r} is not an angle in [-180, 180]")
        return Correction(cam, epoch, sequence, bool(what & SWAP_HANDS), bool(what & SWAP_FEET), t_cap,
                          float(view) if what & VIEW_VALID else None)
    if kind in (MSG_SETUP, MSG_SETUP_REPLY, MSG_PREVIEW):
        from hal import setupwire    # its own module (its layout there); imports this one

        return setupwire.decode(data)
    raise WireError(f"blobcap message: unknown message type {kind}")
