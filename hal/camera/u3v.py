# SPDX-License-Identifier: MIT
"""USB3 Vision cameras over pyusb: ``usb://VID:PID`` when the device has a U3V interface.

`hal.camera.usb` finds the device and calls `U3VCamera.open_device`. What happens then:

1. Discovery: the U3V control interface (class 0xEF, subclass 0x05, protocol 0x00; a bulk OUT and a
   bulk IN endpoint), the event interface (protocol 0x01; not used) and the streaming interface
   (protocol 0x02; one bulk IN endpoint); the device-info descriptor (class-specific, type 0x24
   subtype 0x01) in the control interface's extra bytes names the strings for GUID, model, serial.
2. Control (U3VCP, the GenCP of USB3 Vision): READMEM / WRITEMEM commands on the control OUT
   endpoint, acknowledgements on control IN. Header ``"U3VC"``, flags (bit 14 = ack requested),
   command id, payload length, request id (incremented per command, 0 skipped). A PENDING_ACK
   answer extends the deadline to the time it names. Reads and writes are cut to the device's
   maximum command / ack transfer lengths (SBRM).
3. Bootstrap registers: the ABRM at address 0 (GenCP version, names, serial, max response time,
   manifest table address, SBRM address, timestamp latch), the SBRM (max transfer lengths, SIRM
   address), the SIRM (required payload, leader, trailer sizes; the transfer sizes the host chooses;
   stream enable).
4. The GenICam XML from the manifest's first entry (plain or zipped), evaluated by `hal.genicam`
   for the features a capture sets: Width, Height, OffsetX/Y, PixelFormat, ExposureTime(+Auto),
   Gain(+Auto), AcquisitionFrameRate(+Enable), TriggerSelector/Mode/Source/Software,
   AcquisitionMode, AcquisitionStart/Stop.
5. Streaming: each block is a leader transfer (``"U3VL"``: block id, payload type, timestamp,
   pixel format, size), the payload in transfers of the sizes written to the SIRM, and a trailer
   (``"U3VT"``: status, valid payload size). A block with a missing transfer, a bad status or a
   short payload is counted (``stats``) and dropped; gaps in block ids count lost blocks.

Time: the leader's timestamp is in device ticks (ABRM timestamp increment ns per tick; 1 ns on most
cameras). `ClockMap` maps it onto the host's CLOCK_MONOTONIC: the ABRM timestamp latch, read between
two host instants at open and once a second while streaming, gives (camera, host) pairs; a line
through the last 32 fits offset and drift (error: half a control round trip). A camera without a
latch falls back to a running minimum of (leader arrival − camera time) that may rise slowly
(`ClockMap.LEAK_PPM`, to follow drift), which is late by the smallest leader latency. The frame's
``t_capture_ns`` is that mapped camera time (the instant the camera stamps: exposure start or end
depends on the vendor), never later than the leader's arrival, strictly increasing.

Pixel formats to BGR: Mono8 (gray to BGR), BayerRG8/GR8/GB8/BG8 (OpenCV demosaic; PFNC names the
2×2 pattern from the top-left pixel, OpenCV's short names from the second row, so the explicit
``COLOR_BayerRGGB2BGR``-style aliases are used), RGB8 (channel swap), BGR8 (as is).

Errors: unplug (ENODEV) is DeviceError; a stalled endpoint is cleared and the transfer retried
once; no answer is DeviceTimeout. Control timeouts run on the real monotonic clock (the device's
deadlines are real), capture instants on the injected clock.

`bench()` measures the driver's per-frame cost on the simulated device.
"""

from __future__ import annotations

import array
import errno
import io
import logging
import re
import struct
import time
import zipfile
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import cv2
import numpy as np

from hal.camera import CameraBase, Frame
from hal.clock import Clock
from hal.errors import BadURL, DeviceError, DeviceTimeout, NotSupported
from hal.url import DeviceURL

__all__ = [
    "PIXEL_FORMATS",
    "ClockMap",
    "Cmd",
    "DeviceInfo",
    "Leader",
    "ManifestEntry",
    "Packet",
    "Status",
    "Trailer",
    "U3VCamera",
    "bench",
    "decode_leader",
    "decode_manifest_entry",
    "decode_packet",
    "decode_trailer",
    "encode_device_info",
    "encode_leader",
    "encode_manifest_entry",
    "encode_packet",
    "encode_trailer",
    "genicam_xml",
    "parse_device_info",
    "parse_readmem",
    "parse_writemem",
    "readmem_cmd",
    "to_bgr",
    "writemem_cmd",
]

logger = logging.getLogger(__name__)

# -- the byte formats (pure; the simulator uses the same functions the other way round) -------------

U3V_CLASS, U3V_SUBCLASS = 0xEF, 0x05
PROTOCOL_CONTROL, PROTOCOL_EVENT, PROTOCOL_STREAM = 0x00, 0x01, 0x02

CMD_MAGIC = 0x43563355                # b"U3VC" read as a little-endian u32
LEADER_MAGIC = 0x4C563355             # b"U3VL"
TRAILER_MAGIC = 0x54563355            # b"U3VT"
FLAG_REQUEST_ACK = 1 << 14
FLAG_RESEND = 1 << 15


class Cmd(IntEnum):
    READMEM = 0x0800
    READMEM_ACK = 0x0801
    WRITEMEM = 0x0802
    WRITEMEM_ACK = 0x0803
    PENDING_ACK = 0x0805
    EVENT = 0x0C00
    EVENT_ACK = 0x0C01


class Status(IntEnum):
    SUCCESS = 0x0000
    NOT_IMPLEMENTED = 0x8001
    INVALID_PARAMETER = 0x8002
    INVALID_ADDRESS = 0x8003
    WRITE_PROTECT = 0x8004
    BAD_ALIGNMENT = 0x8005
    ACCESS_DENIED = 0x8006
    BUSY = 0x8007
    MSG_TIMEOUT = 0x800B
    INVALID_HEADER = 0x800E
    WRONG_CONFIG = 0x800F
    ERROR = 0x8FFF
    RESEND_NOT_SUPPORTED = 0xA001
    STREAM_ENDPOINT_HALTED = 0xA002
    PAYLOAD_SIZE_NOT_ALIGNED = 0xA003
    SI_REGISTERS_INCONSISTENT = 0xA004
    DATA_DISCARDED = 0xA100
    DATA_OVERRUN = 0xA101


def status_name(code: int) -> str:
    try:
        return f"0x{code:04x} {Status(code).name}"
    except ValueError:
        return f"0x{code:04x}"


HEADER = struct.Struct("<IHHHH")       # magic, flags (command) or status (ack), command id, scd length, request id


@dataclass(frozen=True)
class Packet:
    """A U3VCP command or acknowledgement. `word` is the flags of a command, the status of an ack."""

    word: int
    command: int
    request_id: int
    scd: bytes


def encode_packet(word: int, command: int, request_id: int, scd: bytes = b"") -> bytes:
    return HEADER.pack(CMD_MAGIC, word, command, len(scd), request_id) + scd


def decode_packet(data: bytes) -> Packet | None:
    """The packet in `data`, or None when it is not one (wrong magic, short, length beyond the data)."""
    if len(data) < HEADER.size:
        return None
    magic, word, command, length, request_id = HEADER.unpack_from(data)
    if magic != CMD_MAGIC or HEADER.size + length > len(data):
        return None
    return Packet(word, command, request_id, bytes(data[HEADER.size:HEADER.size + length]))


def readmem_cmd(request_id: int, address: int, length: int) -> bytes:
    return encode_packet(FLAG_REQUEST_ACK, Cmd.READMEM, request_id, struct.pack("<QHH", address, 0, length))


def writemem_cmd(request_id: int, address: int, data: bytes) -> bytes:
    return encode_packet(FLAG_REQUEST_ACK, Cmd.WRITEMEM, request_id, struct.pack("<Q", address) + bytes(data))


def parse_readmem(scd: bytes) -> tuple[int, int]:
    """(address, length) of a READMEM command's payload."""
    address, _, length = struct.unpack("<QHH", scd[:12])
    return address, length


def parse_writemem(scd: bytes) -> tuple[int, bytes]:
    """(address, data) of a WRITEMEM command's payload."""
    return struct.unpack("<Q", scd[:8])[0], bytes(scd[8:])


def writemem_ack_scd(length_written: int) -> bytes:
    return struct.pack("<HH", 0, length_written)


def pending_ack_scd(timeout_ms: int) -> bytes:
    return struct.pack("<HH", 0, timeout_ms)


def next_request_id(request_id: int) -> int:
    return 1 if request_id >= 0xFFFF else request_id + 1     # 0 is never used: it marks "no id" in some stacks


LEADER = struct.Struct("<IHHQHHQIIIIIHH")      # 52 bytes
TRAILER = struct.Struct("<IHHQHHQI")           # 32 bytes
PAYLOAD_IMAGE = 0x0001


@dataclass(frozen=True)
class Leader:
    block_id: int
    timestamp_ticks: int
    pixel_format: int
    width: int
    height: int
    offset_x: int = 0
    offset_y: int = 0
    padding_x: int = 0
    payload_type: int = PAYLOAD_IMAGE


@dataclass(frozen=True)
class Trailer:
    block_id: int
    status: int
    valid_payload_bytes: int
    height: int


def encode_leader(lead: Leader) -> bytes:
    return LEADER.pack(LEADER_MAGIC, 0, LEADER.size, lead.block_id, 0, lead.payload_type, lead.timestamp_ticks,
                       lead.pixel_format, lead.width, lead.height, lead.offset_x, lead.offset_y, lead.padding_x, 0)


def decode_leader(data: bytes | memoryview) -> Leader | None:
    if len(data) < LEADER.size:
        return None
    (magic, _, _, block, _, ptype, ts, pf, w, h, ox, oy, px, _) = LEADER.unpack_from(data)
    if magic != LEADER_MAGIC:
        return None
    return Leader(block, ts, pf, w, h, ox, oy, px, ptype)


def encode_trailer(tr: Trailer) -> bytes:
    return TRAILER.pack(TRAILER_MAGIC, 0, TRAILER.size, tr.block_id, tr.status, 0, tr.valid_payload_bytes, tr.height)


def decode_trailer(data: bytes | memoryview) -> Trailer | None:
    # U3V 1.0 trailers may end before size_y (28 bytes); accept both
    if len(data) < 28 or struct.unpack_from("<I", data)[0] != TRAILER_MAGIC:
        return None
    _, _, _, block, status, _, valid = struct.unpack_from("<IHHQHHQ", data)
    height = struct.unpack_from("<I", data, 28)[0] if len(data) >= 32 else 0
    return Trailer(block, status, valid, height)


def _magic(data: Any) -> int:
    return struct.unpack_from("<I", data)[0] if len(data) >= 4 else 0


DEVICE_INFO = struct.Struct("<BBBIIBBBBBBBBB")   # 20 bytes: the U3V device-info descriptor
CS_INTERFACE, DEVICE_INFO_SUBTYPE = 0x24, 0x01


@dataclass(frozen=True)
class DeviceInfo:
    gencp_version: int
    u3v_version: int
    guid_index: int
    vendor_index: int
    model_index: int
    family_index: int
    device_version_index: int
    manufacturer_info_index: int
    serial_index: int
    user_name_index: int
    speed_support: int


def encode_device_info(info: DeviceInfo) -> bytes:
    return DEVICE_INFO.pack(DEVICE_INFO.size, CS_INTERFACE, DEVICE_INFO_SUBTYPE, info.gencp_version, info.u3v_version,
                            info.guid_index, info.vendor_index, info.model_index, info.family_index,
                            info.device_version_index, info.manufacturer_info_index, info.serial_index,
                            info.user_name_index, info.speed_support)


def parse_device_info(extra: bytes) -> DeviceInfo | None:
    """The device-info descriptor among an interface's class-specific descriptors, or None."""
    pos = 0
    while pos + 2 <= len(extra):
        length = extra[pos]
        if length < 2:
            return None
        if extra[pos + 1] == CS_INTERFACE and pos + 3 <= len(extra) and extra[pos + 2] == DEVICE_INFO_SUBTYPE \
                and length >= DEVICE_INFO.size and pos + DEVICE_INFO.size <= len(extra):
            return DeviceInfo(*DEVICE_INFO.unpack_from(extra, pos)[3:])
        pos += length
    return None


MANIFEST_ENTRY = struct.Struct("<HBBIQQ20s20s")  # 64 bytes
SCHEMA_XML, SCHEMA_ZIP = 0, 1


@dataclass(frozen=True)
class ManifestEntry:
    version: tuple[int, int, int]       # the XML file's major, minor, subminor
    schema_type: int                    # 0 plain XML, 1 zip (bits 10-15 of the file format info)
    address: int
    size: int
    sha1: bytes = b"\0" * 20


def encode_manifest_entry(e: ManifestEntry) -> bytes:
    major, minor, sub = e.version
    info = (1 << 24) | (1 << 16) | (e.schema_type << 10)      # schema version 1.1
    return MANIFEST_ENTRY.pack(sub, minor, major, info, e.address, e.size, e.sha1, b"\0" * 20)


def decode_manifest_entry(data: bytes) -> ManifestEntry:
    sub, minor, major, info, address, size, sha1, _ = MANIFEST_ENTRY.unpack_from(data)
    return ManifestEntry((major, minor, sub), (info >> 10) & 0x3F, address, size, sha1)


def genicam_xml(blob: bytes, schema_type: int) -> bytes:
    """The XML text of a manifest file: as is, or the first file of the zip."""
    if schema_type == SCHEMA_ZIP:
        with zipfile.ZipFile(io.BytesIO(blob)) as z:
            names = [n for n in z.namelist() if not n.endswith("/")]
            xml_names = [n for n in names if n.lower().endswith(".xml")] or names
            return z.read(xml_names[0])
    if schema_type != SCHEMA_XML:
        raise ValueError(f"manifest file type {schema_type} is neither XML (0) nor zip (1)")
    return blob.rstrip(b"\0")


# ABRM (at address 0), SBRM and SIRM (at the addresses the ABRM and SBRM give) register offsets
ABRM_GENCP_VERSION, ABRM_MANUFACTURER, ABRM_MODEL, ABRM_FAMILY = 0x000, 0x004, 0x044, 0x084
ABRM_DEVICE_VERSION, ABRM_MANUFACTURER_INFO, ABRM_SERIAL, ABRM_USER_NAME = 0x0C4, 0x104, 0x144, 0x184
ABRM_CAPABILITY, ABRM_MAX_RESPONSE_MS, ABRM_MANIFEST_TABLE, ABRM_SBRM = 0x1C4, 0x1CC, 0x1D0, 0x1D8
ABRM_TIMESTAMP, ABRM_TIMESTAMP_LATCH, ABRM_TIMESTAMP_INCREMENT = 0x1F0, 0x1F8, 0x1FC
ABRM_SIZE = 0x210
SBRM_U3V_VERSION, SBRM_MAX_CMD, SBRM_MAX_ACK, SBRM_NUM_STREAMS, SBRM_SIRM = 0x00, 0x14, 0x18, 0x1C, 0x20
SBRM_SIZE = 0x48
SIRM_INFO, SIRM_CONTROL, SIRM_REQ_PAYLOAD, SIRM_REQ_LEADER, SIRM_REQ_TRAILER = 0x00, 0x04, 0x08, 0x10, 0x14
SIRM_MAX_LEADER, SIRM_PAYLOAD_SIZE, SIRM_PAYLOAD_COUNT, SIRM_FINAL1, SIRM_FINAL2 = 0x18, 0x1C, 0x20, 0x24, 0x28
SIRM_MAX_TRAILER = 0x2C
SIRM_SIZE = 0x30
SIRM_STREAM_ENABLE = 1

# URL name -> (PFNC name, PFNC code, bytes per pixel)
PIXEL_FORMATS = {
    "mono8": ("Mono8", 0x01080001, 1),
    "bayer_gr8": ("BayerGR8", 0x01080008, 1),
    "bayer_rg8": ("BayerRG8", 0x01080009, 1),
    "bayer_gb8": ("BayerGB8", 0x0108000A, 1),
    "bayer_bg8": ("BayerBG8", 0x0108000B, 1),
    "rgb8": ("RGB8", 0x02180014, 3),
    "bgr8": ("BGR8", 0x02180015, 3),
}
_BY_CODE = {code: (name, bpp) for name, code, bpp in PIXEL_FORMATS.values()}
_DEMOSAIC = {"BayerRG8": cv2.COLOR_BayerRGGB2BGR, "BayerGR8": cv2.COLOR_BayerGRBG2BGR,
             "BayerGB8": cv2.COLOR_BayerGBRG2BGR, "BayerBG8": cv2.COLOR_BayerBGGR2BGR}


def to_bgr(payload: np.ndarray, pixel_format: int, width: int, height: int, padding_x: int = 0) -> np.ndarray:
    """H×W×3 BGR uint8 (a new array) from a block's payload bytes. ValueError for other formats."""
    if pixel_format not in _BY_CODE:
        raise ValueError(f"pixel format 0x{pixel_format:08x} is not one blobcap converts")
    name, bpp = _BY_CODE[pixel_format]
    stride = width * bpp + padding_x
    rows = payload[:stride * height].reshape(height, stride)[:, :width * bpp]
    if bpp == 1:
        if name == "Mono8":
            return cv2.cvtColor(rows, cv2.COLOR_GRAY2BGR)
        return cv2.cvtColor(rows, _DEMOSAIC[name])
    image = rows.reshape(height, width, 3)
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if name == "RGB8" else image.copy()


class ClockMap:
    """Camera ticks to host ns (module docstring, "Time").

    With timestamp latches (`latch`: a camera reading bracketed by two host instants, taken at open
    and every `RELATCH_S` while streaming): host = camera + offset + drift·(camera − ref), a least-
    squares line through the last `WINDOW` latches once they span a second (the midpoint's error is
    at most half the bracket, a control round trip). Without latches: offset = min(offset +
    LEAK_PPM·Δcamera, arrival − camera), the leading edge of the latency; that places the instant
    late by the smallest leader latency seen, and the leak lets it follow drift either way.
    Either way the result is clamped to the leader's arrival (a stamp cannot be later) and made
    strictly increasing (a refit may move the line back by the latch jitter)."""

    LEAK_PPM = 100.0
    WINDOW = 32
    RELATCH_S = 1.0

    def __init__(self, tick_ns: int) -> None:
        self.tick_ns = max(1, int(tick_ns))
        self.offset_ns: int | None = None
        self.drift = 0.0                        # host ns per camera ns, minus one
        self._ref_ns = 0
        self._latches: list[tuple[int, int, int]] = []    # (camera ns, host midpoint ns, half bracket ns)
        self._last_camera_ns: int | None = None
        self._last_host_ns: int | None = None

    def latch(self, camera_ticks: int, host_before_ns: int, host_after_ns: int) -> None:
        cam = camera_ticks * self.tick_ns
        self._latches = [*self._latches[-(self.WINDOW - 1):],
                         (cam, (host_before_ns + host_after_ns) // 2, (host_after_ns - host_before_ns) // 2)]
        cams = np.array([c for c, _, _ in self._latches], np.float64)
        offsets = np.array([h - c for c, h, _ in self._latches], np.float64)
        if len(self._latches) >= 3 and cams[-1] - cams[0] >= 1e9:
            self._ref_ns = int(cams[-1])
            slope, intercept = np.polyfit(cams - cams[-1], offsets, 1)
            self.drift, self.offset_ns = float(slope), int(np.rint(intercept))
        else:
            best = min(self._latches, key=lambda x: x[2])          # the tightest bracket
            self._ref_ns, self.offset_ns, self.drift = best[0], best[1] - best[0], 0.0

    def to_host(self, camera_ticks: int, arrival_ns: int) -> int:
        cam_ns = camera_ticks * self.tick_ns
        if self._latches:
            t = cam_ns + self.offset_ns + int(self.drift * (cam_ns - self._ref_ns))
        else:
            bound = arrival_ns - cam_ns
            if self.offset_ns is None or self._last_camera_ns is None:
                self.offset_ns = bound
            else:
                leak = int(max(0, cam_ns - self._last_camera_ns) * self.LEAK_PPM * 1e-6)
                self.offset_ns = min(self.offset_ns + leak, bound)
            t = cam_ns + self.offset_ns
        t = min(t, arrival_ns)
        if self._last_host_ns is not None and t <= self._last_host_ns:
            t = min(self._last_host_ns + 1, arrival_ns)
        self._last_camera_ns, self._last_host_ns = cam_ns, t
        return t


# -- the transport ----------------------------------------------------------------------------------

class GenCPError(DeviceError):
    """The camera answered a command with a status other than success."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


class Transport:
    """Bulk transfers with the driver's error policy: ENODEV → DeviceError (unplugged), EPIPE →
    clear_halt and retry once, timeout → None."""

    def __init__(self, dev: Any, url: str) -> None:
        self.dev = dev
        self.url = url
        self.stalls_cleared = 0

    def _fail(self, exc: Exception, what: str) -> DeviceError:
        from hal.camera.usb import usb_failure

        return usb_failure(self.url, exc, f"while {what}")

    def _call(self, fn: Any, endpoint: int, what: str) -> Any:
        import usb.core

        for attempt in (0, 1):
            try:
                return fn()
            except usb.core.USBTimeoutError:
                return None
            except usb.core.USBError as exc:
                if getattr(exc, "errno", None) == errno.EPIPE and attempt == 0:
                    # A halted endpoint stays halted until the host clears it (USB 2.0 §9.4.5)
                    try:
                        self.dev.clear_halt(endpoint)
                    except usb.core.USBError as exc2:
                        raise self._fail(exc2, f"clearing a stall on endpoint 0x{endpoint:02x}") from None
                    self.stalls_cleared += 1
                    continue
                if getattr(exc, "errno", None) == errno.ETIMEDOUT:
                    return None
                raise self._fail(exc, what) from None
        return None

    def write(self, endpoint: int, data: bytes, timeout_ms: int, what: str) -> int | None:
        return self._call(lambda: self.dev.write(endpoint, data, timeout_ms), endpoint, what)

    def read_into(self, endpoint: int, buffer: array.array, timeout_ms: int, what: str) -> int | None:
        return self._call(lambda: self.dev.read(endpoint, buffer, timeout_ms), endpoint, what)


class ControlChannel:
    """U3VCP READMEM/WRITEMEM over the control endpoints (module docstring, point 2); it is the
    `hal.genicam.Port` the node map reads through."""

    TRIES = 2

    def __init__(self, transport: Transport, ep_out: int, ep_in: int) -> None:
        self.t = transport
        self.ep_out, self.ep_in = ep_out, ep_in
        self.response_ms = 100                 # until the ABRM says; GenCP's default is far shorter
        self.max_cmd_bytes = 64 + HEADER.size  # conservative until the SBRM says
        self.max_ack_bytes = 64 + HEADER.size
        self.request_id = 0
        self.pending_acks = 0                  # PENDING_ACKs seen (a statistic the tests read)
        self._ack = array.array("B", bytes(65536 + HEADER.size))

    def _transact(self, command: int, make: Any, expect: int, what: str) -> bytes:
        for _ in range(self.TRIES):
            self.request_id = next_request_id(self.request_id)
            packet = make(self.request_id)
            if self.t.write(self.ep_out, packet, max(self.response_ms, 100), what) is None:
                continue
            deadline = time.monotonic() + self.response_ms / 1000
            while True:
                left_ms = int((deadline - time.monotonic()) * 1000)
                if left_ms <= 0:
                    break
                n = self.t.read_into(self.ep_in, self._ack, left_ms, what)
                if n is None:
                    break
                ack = decode_packet(memoryview(self._ack)[:n])
                if ack is None or ack.request_id != self.request_id:
                    continue                   # a stale answer to a command that timed out: skip it
                if ack.command == Cmd.PENDING_ACK:
                    self.pending_acks += 1
                    timeout_ms = struct.unpack("<HH", ack.scd[:4])[1] if len(ack.scd) >= 4 else self.response_ms
                    deadline = time.monotonic() + timeout_ms / 1000
                    continue
                if ack.word != Status.SUCCESS:
                    raise GenCPError(f"camera {self.t.url}: {what} refused ({status_name(ack.word)})", ack.word)
                if ack.command != expect:
                    continue
                return ack.scd
        raise DeviceTimeout(f"camera {self.t.url}: no answer while {what} ({self.TRIES} tries of "
                            f"{self.response_ms} ms); replug the camera or check it is not used by another program")

    def read(self, address: int, length: int) -> bytes:
        out = bytearray()
        # READMEM's length field is 16 bits; whole words, as some devices refuse unaligned reads
        chunk = max(4, min(0xFFFC, self.max_ack_bytes - HEADER.size) // 4 * 4)
        while len(out) < length:
            n = min(chunk, length - len(out))
            at = address + len(out)
            scd = self._transact(Cmd.READMEM, lambda rid, at=at, n=n: readmem_cmd(rid, at, n), Cmd.READMEM_ACK,
                                 f"reading {n} bytes at 0x{at:x}")
            if len(scd) < n:
                raise DeviceError(f"camera {self.t.url}: read at 0x{at:x} returned {len(scd)} of {n} bytes; "
                                  f"replug the camera")
            out += scd[:n]
        return bytes(out)

    def write(self, address: int, data: bytes) -> None:
        chunk = max(4, (self.max_cmd_bytes - HEADER.size - 8) // 4 * 4)
        for pos in range(0, len(data), chunk):
            part = bytes(data[pos:pos + chunk])
            at = address + pos
            self._transact(Cmd.WRITEMEM, lambda rid, at=at, part=part: writemem_cmd(rid, at, part), Cmd.WRITEMEM_ACK,
                           f"writing {len(part)} bytes at 0x{at:x}")

    def u32(self, address: int) -> int:
        return struct.unpack("<I", self.read(address, 4))[0]

    def u64(self, address: int) -> int:
        return struct.unpack("<Q", self.read(address, 8))[0]

    def text(self, address: int, length: int = 64) -> str:
        return self.read(address, length).split(b"\0", 1)[0].decode("utf-8", "replace")


# -- the camera --------------------------------------------------------------------------------------

def _endpoints(intf: Any) -> tuple[list[int], list[int]]:
    outs = [ep.bEndpointAddress for ep in intf if not ep.bEndpointAddress & 0x80]
    ins = [ep.bEndpointAddress for ep in intf if ep.bEndpointAddress & 0x80]
    return outs, ins


def _align(n: int, alignment: int) -> int:
    return (n + alignment - 1) // alignment * alignment


class U3VCamera(CameraBase):
    """One USB3 Vision camera (module docstring). ``stats``: frames, incomplete (dropped), lost
    (block-id gaps), stray (transfers outside a block), stalls (cleared)."""

    MAX_TRANSFER_BYTES = 1 << 20        # per payload transfer; Aravis' default, within usbfs' limits

    def __init__(self) -> None:          # use open_device
        self.url = ""
        self.closed = True

    # -- opening --

    @classmethod
    def open_device(cls, dev: Any, url: DeviceURL, clock: Clock) -> U3VCamera:
        cam = cls()
        cam.url, cam.clock, cam.device = url.text, clock, dev
        cam.paced = url["backend"] != "sim"      # the simulated camera streams as fast as the host reads
        cam.stats = {"frames": 0, "incomplete": 0, "lost": 0, "stray": 0, "stalls": 0}
        cam._claimed: list[int] = []
        try:
            cam._open(url)
        except BaseException:
            cam._release()
            raise
        return cam

    def _open(self, url: DeviceURL) -> None:
        import usb.core
        import usb.util

        try:
            try:
                cfg = self.device.get_active_configuration()
            except usb.core.USBError as exc:
                if exc.errno == errno.EACCES:
                    raise
                self.device.set_configuration()
                cfg = self.device.get_active_configuration()
        except usb.core.USBError as exc:
            raise Transport(self.device, self.url)._fail(exc, "opening it") from None
        control = stream = None
        for intf in cfg:
            if (intf.bInterfaceClass, intf.bInterfaceSubClass) != (U3V_CLASS, U3V_SUBCLASS):
                continue
            if intf.bInterfaceProtocol == PROTOCOL_CONTROL and control is None:
                control = intf
            elif intf.bInterfaceProtocol == PROTOCOL_STREAM and stream is None:
                stream = intf
        if control is None or stream is None:
            raise NotSupported(f"camera {self.url}: the USB3 Vision device has no "
                               f"{'control' if control is None else 'streaming'} interface; it cannot stream to "
                               f"blobcap (check its firmware with the vendor's tool)")
        outs, ins = _endpoints(control)
        _, stream_ins = _endpoints(stream)
        if not outs or not ins or not stream_ins:
            raise NotSupported(f"camera {self.url}: the USB3 Vision interfaces lack bulk endpoints; update the "
                               f"camera's firmware")
        self.info = parse_device_info(bytes(control.extra_descriptors or b""))
        self.transport = Transport(self.device, self.url)
        for intf in (control, stream):
            number = intf.bInterfaceNumber
            try:
                if self.device.is_kernel_driver_active(number):
                    self.device.detach_kernel_driver(number)
            except (NotImplementedError, usb.core.USBError):
                pass
            try:
                usb.util.claim_interface(self.device, number)
            except usb.core.USBError as exc:
                if exc.errno == errno.EBUSY:
                    raise DeviceError(f"camera {self.url}: its interface {number} is in use by another program "
                                      f"(a vendor viewer, Aravis); close it and retry") from None
                raise self.transport._fail(exc, "claiming its interfaces") from None
            self._claimed.append(number)
        self.stream_ep = stream_ins[0]
        self.ctrl = ControlChannel(self.transport, outs[0], ins[0])
        self._bootstrap()
        self._load_nodes()
        self.closed = False
        self._stop_stream(quiet=True)       # a crashed session may have left it streaming
        self._configure(url)
        self._start_stream()

    def _bootstrap(self) -> None:
        c = self.ctrl
        self.response_ms = c.u32(ABRM_MAX_RESPONSE_MS)
        c.response_ms = max(20, min(self.response_ms, 5000))
        self.vendor, self.model, self.serial = c.text(ABRM_MANUFACTURER), c.text(ABRM_MODEL), c.text(ABRM_SERIAL)
        self.gencp_version = c.u32(ABRM_GENCP_VERSION)
        sbrm = c.u64(ABRM_SBRM)
        c.max_cmd_bytes = min(65536 + HEADER.size, max(HEADER.size + 16, c.u32(sbrm + SBRM_MAX_CMD)))
        c.max_ack_bytes = min(65536 + HEADER.size, max(HEADER.size + 16, c.u32(sbrm + SBRM_MAX_ACK)))
        if c.u32(sbrm + SBRM_NUM_STREAMS) < 1:
            raise NotSupported(f"camera {self.url}: the camera reports no stream channel; it cannot stream images")
        self.sirm = c.u64(sbrm + SBRM_SIRM)
        self.manifest_table = c.u64(ABRM_MANIFEST_TABLE)
        self.tick_ns = c.u64(ABRM_TIMESTAMP_INCREMENT) or 1

    def _load_nodes(self) -> None:
        from hal.genicam import GenICamError, NodeMap

        c = self.ctrl
        if c.u64(self.manifest_table) < 1:
            raise NotSupported(f"camera {self.url}: its manifest lists no GenICam file; blobcap cannot drive it")
        entry = decode_manifest_entry(c.read(self.manifest_table + 8, MANIFEST_ENTRY.size))
        blob = c.read(entry.address, entry.size)
        try:
            self.xml = genicam_xml(blob, entry.schema_type)
            self.nodes = NodeMap(self.xml, c)
        except (ValueError, zipfile.BadZipFile) as exc:
            raise NotSupported(f"camera {self.url}: its GenICam file cannot be read ({exc}); report the model "
                               f"({self.vendor} {self.model}) with the file from the vendor's tool") from None
        self._genicam_error = GenICamError

    # -- features --

    def feature(self, name: str) -> Any:
        """A GenICam feature's current value, read from the camera."""
        return self.nodes.get(name)

    def _set(self, name: str, value: Any, fix: str = "") -> None:
        if not self.nodes.has(name):
            raise NotSupported(f"camera {self.url}: the camera has no {name} feature; {fix or 'leave it out of the URL'}")
        try:
            self.nodes.set(name, value)
        except GenCPError as exc:
            limits = ""
            if self.nodes.kind(name) in ("Integer", "Float"):
                lo, hi, _ = self.nodes.limits(name)
                limits = f"; it takes {lo}..{hi}" if lo is not None and hi is not None else ""
            raise DeviceError(f"camera {self.url}: the camera refused {name}={value} ({status_name(exc.status)})"
                              f"{limits}; {fix or 'change the URL'}") from None
        except self._genicam_error as exc:
            raise BadURL(f"camera {self.url}: {exc}; {fix or 'change the URL'}") from None

    def _maybe(self, name: str, value: Any) -> None:
        """Set a feature a camera may lack (auto modes, selectors); absent is fine."""
        if self.nodes.has(name):
            self._set(name, value)

    def _configure(self, url: DeviceURL) -> None:
        self._maybe("TriggerMode", "Off")       # a triggered camera refuses some settings
        self._maybe("AcquisitionMode", "Continuous")
        if url["pixel_format"] is not None:
            name = PIXEL_FORMATS[url["pixel_format"]][0] if url["pixel_format"] in PIXEL_FORMATS else None
            offered = [k for k, v in PIXEL_FORMATS.items() if v[0] in self.nodes.entries("PixelFormat")]
            if name is None or name not in self.nodes.entries("PixelFormat"):
                raise BadURL(f"camera {self.url}: pixel_format={url['pixel_format']} is not offered by this camera; "
                             f"use one of {', '.join(offered)}")
            self._set("PixelFormat", name)
        self._set_region(url["mode"])
        if url["exposure"] is not None:
            self._maybe("ExposureAuto", "Off")
            self._set("ExposureTime", float(url["exposure"]), "change exposure= (µs)")
        if url["gain"] is not None:
            self._maybe("GainAuto", "Off")
            self._set("Gain", float(url["gain"]), "change gain= (dB)")
        if url["fps"] is not None:
            self._maybe("AcquisitionFrameRateEnable", True)
            self._set("AcquisitionFrameRate", float(url["fps"]), "lower fps= or shorten exposure=")
        self.trigger = url["trigger"]
        if self.trigger != "off":
            self._maybe("TriggerSelector", "FrameStart")
            self._set("TriggerSource", "Line0" if self.trigger == "line0" else "Software", "use trigger=off")
            self._set("TriggerMode", "On", "use trigger=off")
        fmt = self.feature("PixelFormat")
        self.pixel_format = next((k for k, v in PIXEL_FORMATS.items() if v[0] == fmt), None)
        if self.pixel_format is None:
            raise NotSupported(f"camera {self.url}: the camera's pixel format {fmt} is not one blobcap converts; "
                               f"add pixel_format= (one of {', '.join(PIXEL_FORMATS)})")
        self.size = (int(self.feature("Width")), int(self.feature("Height")))
        self.fps = float(self.feature("AcquisitionFrameRate")) if self.nodes.has("AcquisitionFrameRate") else 0.0

    def _set_region(self, mode: str | None) -> None:
        wmax = int(self.feature("WidthMax")) if self.nodes.has("WidthMax") else self.nodes.limits("Width")[1]
        hmax = int(self.feature("HeightMax")) if self.nodes.has("HeightMax") else self.nodes.limits("Height")[1]
        if mode is None:
            w, h = wmax, hmax
        else:
            m = re.fullmatch(r"(\d+)[xX](\d+)", mode)
            if not m:
                raise BadURL(f"camera {self.url}: mode={mode!r} is not WxH; write e.g. mode=1280x1024")
            w, h = int(m.group(1)), int(m.group(2))
        for name, v, vmax in (("Width", w, wmax), ("Height", h, hmax)):
            lo, _, inc = self.nodes.limits(name)
            inc = int(inc or 1)
            if not (int(lo or 1) <= v <= vmax) or v % inc:
                raise BadURL(f"camera {self.url}: mode={mode} is not a region this camera offers ({name} "
                             f"{lo}..{vmax} in steps of {inc}); pick one, e.g. mode={wmax}x{hmax}")
        self._maybe("OffsetX", 0)
        self._maybe("OffsetY", 0)
        self._set("Width", w, "change mode=")
        self._set("Height", h, "change mode=")
        # centre the region; offsets in steps of the Bayer tile keep the colour phase
        for name, v, vmax in (("OffsetX", w, wmax), ("OffsetY", h, hmax)):
            if self.nodes.has(name):
                inc = max(2, int(self.nodes.limits(name)[2] or 1))
                self._set(name, (vmax - v) // 2 // inc * inc)

    # -- streaming --

    def _start_stream(self) -> None:
        c, s = self.ctrl, self.sirm
        alignment = 1 << (c.u32(s + SIRM_INFO) >> 24)
        self.payload_bytes = c.u64(s + SIRM_REQ_PAYLOAD)
        leader = _align(max(c.u32(s + SIRM_REQ_LEADER), LEADER.size), alignment)
        trailer = _align(max(c.u32(s + SIRM_REQ_TRAILER), TRAILER.size), alignment)
        size = min(self.payload_bytes, self.MAX_TRANSFER_BYTES // alignment * alignment)
        count, rest = divmod(self.payload_bytes, size)
        final1 = _align(rest, alignment) if rest else 0
        for reg, v in ((SIRM_MAX_LEADER, leader), (SIRM_MAX_TRAILER, trailer), (SIRM_PAYLOAD_SIZE, size),
                       (SIRM_PAYLOAD_COUNT, count), (SIRM_FINAL1, final1), (SIRM_FINAL2, 0)):
            c.write(s + reg, struct.pack("<I", v))
        self._transfers = [size] * count + ([final1] if final1 else [])
        self._buffers = {n: array.array("B", bytes(n)) for n in set(self._transfers) | {leader, trailer}}
        self._leader_buf, self._trailer_buf = self._buffers[leader], self._buffers[trailer]
        self._payload = np.empty(self.payload_bytes + max(self._transfers), np.uint8)
        self._pending_leader: Leader | None = None
        self._pending_arrival = 0
        self._last_block: int | None = None
        self.clock_map = ClockMap(self.tick_ns)
        self._has_latch = True
        self._latch_clock()
        c.write(s + SIRM_CONTROL, struct.pack("<I", SIRM_STREAM_ENABLE))
        try:
            self._maybe("TLParamsLocked", 1)  # SFNC: transport-layer settings locked while acquiring
            self.nodes.execute("AcquisitionStart")
        except GenCPError as exc:
            raise DeviceError(f"camera {self.url}: the camera refused AcquisitionStart ({status_name(exc.status)}); "
                              f"check the URL's settings together (fps= against exposure=)") from None
        exposure_ms = float(self.feature("ExposureTime")) / 1000 if self.nodes.has("ExposureTime") else 0.0
        period_ms = 1000 / self.fps if self.fps > 0 else 100.0
        self.frame_timeout_ms = int(2000 + 3 * (period_ms + exposure_ms))

    def _latch_clock(self) -> None:
        """A timestamp latch for the clock map (skipped for good on a camera without one)."""
        self._next_latch_s = time.monotonic() + ClockMap.RELATCH_S
        if not self._has_latch:
            return
        try:
            before = self.clock.now_ns()
            self.ctrl.write(ABRM_TIMESTAMP_LATCH, struct.pack("<I", 1))
            after = self.clock.now_ns()       # the camera latched while the write was in flight
            ticks = self.ctrl.u64(ABRM_TIMESTAMP)
        except GenCPError:
            self._has_latch = False           # no latch: the running minimum alone sets the offset
            return
        self.clock_map.latch(ticks, before, after)

    def _stop_stream(self, quiet: bool = False) -> None:
        try:
            self.nodes.execute("AcquisitionStop")
            if self.nodes.has("TLParamsLocked"):
                self.nodes.set("TLParamsLocked", 0)
            self.ctrl.write(self.sirm + SIRM_CONTROL, struct.pack("<I", 0))
            self.device.clear_halt(self.stream_ep)     # drop what the endpoint still holds
        except Exception:
            if not quiet:
                logger.debug("%s: stopping the stream failed", self.url, exc_info=True)

    def _read(self, buffer: array.array, what: str, timeout_ms: int | None = None) -> int | None:
        before = self.transport.stalls_cleared
        n = self.transport.read_into(self.stream_ep, buffer, timeout_ms or self.frame_timeout_ms, what)
        if self.transport.stalls_cleared != before:
            self.stats["stalls"] += 1
            self._stalled = True
        return n

    def _receive_block(self) -> tuple[Leader, int, int] | None:
        """One block into self._payload: (leader, payload bytes, leader arrival ns), or None when the
        block was incomplete (counted). DeviceTimeout when nothing arrives."""
        self._stalled = False
        if self._pending_leader is not None:
            leader, arrival = self._pending_leader, self._pending_arrival
            self._pending_leader = None
        else:
            n = self._read(self._leader_buf, "waiting for a frame")
            arrival = self.clock.now_ns()
            if n is None:
                hint = {"line0": "check the trigger wiring on line 0", "software": "the software trigger was sent"}
                raise DeviceTimeout(f"camera {self.url}: no frame for {self.frame_timeout_ms} ms; "
                                    f"{hint.get(self.trigger, 'check the cable and exposure=')}")
            leader = decode_leader(memoryview(self._leader_buf)[:n])
            if leader is None:
                self.stats["stray"] += 1
                return None
        if self._last_block is not None and leader.block_id > self._last_block + 1:
            self.stats["lost"] += leader.block_id - self._last_block - 1
        self._last_block = leader.block_id
        offset = 0
        for size in self._transfers:
            buf = self._buffers[size]
            n = self._read(buf, "receiving a frame")
            if n is None:
                self.stats["incomplete"] += 1
                return None
            if self._stalled or (n <= LEADER.size and _magic(buf) in (LEADER_MAGIC, TRAILER_MAGIC)):
                if _magic(buf) == LEADER_MAGIC:      # the rest of this block never came
                    self._pending_leader = decode_leader(memoryview(buf)[:n])
                    self._pending_arrival = self.clock.now_ns()
                self.stats["incomplete"] += 1
                return None
            self._payload[offset:offset + n] = np.frombuffer(buf, np.uint8, n)
            offset += n
            if n < size:
                break                                 # a short transfer ends the payload
        n = self._read(self._trailer_buf, "receiving a frame's trailer")
        trailer = decode_trailer(memoryview(self._trailer_buf)[:n]) if n else None
        if trailer is None:
            if n and _magic(self._trailer_buf) == LEADER_MAGIC:
                self._pending_leader = decode_leader(memoryview(self._trailer_buf)[:n])
                self._pending_arrival = self.clock.now_ns()
            self.stats["incomplete"] += 1
            return None
        name_bpp = _BY_CODE.get(leader.pixel_format)
        need = (leader.width * name_bpp[1] + leader.padding_x) * leader.height if name_bpp else self.payload_bytes
        if trailer.block_id != leader.block_id or trailer.status != Status.SUCCESS \
                or min(offset, trailer.valid_payload_bytes) < need:
            self.stats["incomplete"] += 1
            return None
        return leader, offset, arrival

    def read(self) -> Frame:
        if self.closed:
            raise DeviceError(f"camera {self.url}: camera is closed; open it again")
        deadline = time.monotonic() + self.frame_timeout_ms / 1000
        while True:
            if self.trigger == "software" and self._pending_leader is None:
                self.nodes.execute("TriggerSoftware")
            got = self._receive_block()
            if got is not None:
                break
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"camera {self.url}: only incomplete frames for {self.frame_timeout_ms} ms "
                                    f"({self.stats['incomplete']} dropped); use a USB 3 port of its own or lower fps=")
        leader, nbytes, arrival = got
        try:
            image = to_bgr(self._payload, leader.pixel_format, leader.width, leader.height, leader.padding_x)
        except ValueError as exc:
            raise NotSupported(f"camera {self.url}: {exc}; set pixel_format= (one of "
                               f"{', '.join(PIXEL_FORMATS)})") from None
        self.stats["frames"] += 1
        if time.monotonic() >= self._next_latch_s:
            self._latch_clock()
        t_capture = self.clock_map.to_host(leader.timestamp_ticks, arrival)
        return Frame(image=image, seq=leader.block_id, t_capture_ns=t_capture,
                     meta={"block_id": leader.block_id, "camera_ns": leader.timestamp_ticks * self.clock_map.tick_ns,
                           "arrival_ns": arrival, "pixel_format": self.pixel_format, "payload_bytes": nbytes})

    # -- closing --

    def _release(self) -> None:
        import usb.util

        for number in getattr(self, "_claimed", []):
            try:
                usb.util.release_interface(self.device, number)
            except Exception:
                logger.debug("%s: releasing interface %d failed", self.url, number, exc_info=True)
        self._claimed = []
        try:
            usb.util.dispose_resources(self.device)
        except Exception:
            logger.debug("%s: disposing of the device failed", self.url, exc_info=True)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._stop_stream()
        self._release()


# -- benchmark ---------------------------------------------------------------------------------------

def bench(frames: int = 100) -> dict[str, float]:
    """The driver's cost per frame at 1280×1024 Mono8 on the simulated device serving one pre-made
    block (no rendering): read() wall time, the simulator's share inside it (slicing its transfers,
    measured by the device), and the difference, the driver's (reassembly, conversion, hand-over,
    pyusb and the fake backend's copies). Medians in ms."""
    import usb.core

    from hal.camera.u3v_sim import SimU3V
    from hal.camera.usb import UsbCamera
    from hal.clock import SystemClock
    from hal.url import parse
    from hal.usbfake import FakeBackend

    url = parse("usb://1209:0001?backend=sim&mode=1280x1024&pixel_format=mono8", {"usb": UsbCamera.SCHEME})
    sim = SimU3V.from_url(url, premade=True)
    dev = usb.core.find(idVendor=0x1209, idProduct=0x0001, backend=FakeBackend([sim]))
    cam = U3VCamera.open_device(dev, url, SystemClock())
    read_ms, device_ms = [], []
    try:
        cam.read()                                  # the first block builds the pre-made transfers
        for _ in range(frames):
            busy0 = sim.stream_busy_ns
            t0 = time.perf_counter_ns()
            cam.read()
            read_ms.append((time.perf_counter_ns() - t0) / 1e6)
            device_ms.append((sim.stream_busy_ns - busy0) / 1e6)
    finally:
        cam.close()
    driver = [r - d for r, d in zip(read_ms, device_ms)]
    return {"frames": frames, "size": "1280x1024", "pixel_format": "mono8",
            "read_ms_median": float(np.median(read_ms)), "device_ms_median": float(np.median(device_ms)),
            "driver_ms_median": float(np.median(driver)), "incomplete": cam.stats["incomplete"]}
