# SPDX-License-Identifier: MIT
"""UVC cameras whose video-streaming interface is BULK, over pyusb: ``usb://VID:PID[?mode=WxH&fps=F&exposure=US]``.

Opened by `hal.camera.usb.UsbCamera` when a video-class (0x0E) device's streaming interface has a
single alternate setting with a bulk IN endpoint (some machine-vision UVC cameras, UVC gadget
firmwares); ordinary webcams stream isochronously and stay refused there with a pointer to
``v4l2://``. Options are declared in `hal.camera.usb`: ``mode`` WxH (default the largest
uncompressed size), ``fps`` one of the size's frame intervals (default its fastest), ``exposure``
µs (auto exposure off: the Camera Terminal's AE_MODE 1 "manual" and EXPOSURE_TIME_ABSOLUTE in
100 µs units, both read back). ``gain``, ``wb``, ``pixel_format`` and ``trigger`` are not UVC
bulk options and are refused.

Protocol (UVC 1.1/1.5; `../shared/reference/hal.md` §2, libuvc and the Linux uvcvideo driver as
references):

* descriptors: the VC interface's class-specific descriptors (VC_HEADER: bcdUVC and
  dwClockFrequency; the Camera Terminal's id and bmControls) and the VS interface's
  (VS_INPUT_HEADER: the endpoint; VS_FORMAT_UNCOMPRESSED with the YUY2 GUID and VS_FORMAT_MJPEG
  with their VS_FRAME descriptors: index, size, frame intervals); other formats are ignored;
* format: YUY2 when the device offers it, MJPEG (decoded with cv2.imdecode) only when it has no
  YUY2 format (no URL option chooses the format);
* probe/commit: SET_CUR(VS_PROBE) with the format, frame and interval, GET_CUR(VS_PROBE), check
  the device kept the format and frame (a changed interval is accepted and reported as ``fps``),
  SET_CUR(VS_COMMIT). The control's length is 26 bytes for bcdUVC < 1.1, 34 for < 1.5, 48 after;
  a device that stalls that length is asked again with the others (devices lie about bcdUVC);
* streaming: after the commit, bulk reads of exactly dwMaxPayloadTransferSize bytes, each one
  payload (it ends with a short packet or at that size); stopping is CLEAR_FEATURE(HALT) on the
  endpoint (``dev.clear_halt``, what Windows and Linux send);
* reassembly (`UvcReassembler`): a frame is the payloads of one FID, ended by EOF or by the FID
  toggling; ERR in any payload drops the frame, a YUYV frame whose byte count is not w×h×2 is
  dropped (a lost payload), an MJPEG frame that does not decode is dropped; each drop is counted
  and leaves a gap in ``seq``;
* uvcvideo, when it holds the interfaces, is detached from both and reattached on close.

``t_capture_ns`` is the injected clock when the bulk read holding the frame's first payload
completed (arrival, as uvcvideo stamps); ``meta["pts"]`` is the device's PTS when it sends one.
``meta`` also has the counters ``frames``, ``dropped``, ``bad_payloads`` and the negotiated
``format``, ``mode``, ``fps``, ``payload_bytes``, ``exposure_us``.

With a real camera a background thread keeps reading the endpoint and `read()` returns the newest
frame (``paced`` True). The simulated device (`hal.camera.uvcbulk_sim`, ``backend=sim``) renders
on demand, so it is read in the caller's thread and every frame is delivered (``paced`` False).
"""

from __future__ import annotations

import errno
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from hal.camera import CameraBase, Frame
from hal.camera.ps3eye import EOF, ERR, FID, PTS, yuyv_to_bgr
from hal.clock import Clock, SystemClock
from hal.errors import BadURL, DeviceError, DeviceTimeout, NotSupported
from hal.url import DeviceURL

__all__ = [
    "FormatDesc",
    "FrameDesc",
    "StreamingInterface",
    "UvcBulkCamera",
    "UvcReassembler",
    "VideoControl",
    "bulk_streaming_interface",
    "pack_probe",
    "parse_vc",
    "parse_vs",
    "probe_length",
    "select_format",
    "unpack_probe",
]

logger = logging.getLogger(__name__)

KERNEL_DRIVER = "uvcvideo"

# -- descriptor constants (UVC 1.5 appendix A) --------------------------------------------------------

UVC_CLASS, SC_VIDEOCONTROL, SC_VIDEOSTREAMING = 0x0E, 0x01, 0x02
CS_INTERFACE = 0x24
VC_HEADER, VC_INPUT_TERMINAL, VC_OUTPUT_TERMINAL = 0x01, 0x02, 0x03
ITT_CAMERA = 0x0201
VS_INPUT_HEADER = 0x01
VS_FORMAT_UNCOMPRESSED, VS_FRAME_UNCOMPRESSED = 0x04, 0x05
VS_FORMAT_MJPEG, VS_FRAME_MJPEG = 0x06, 0x07
GUID_YUY2 = b"YUY2" + bytes.fromhex("00001000800000aa00389b71")

# -- requests --------------------------------------------------------------------------------------------

REQ_SET = 0x21                # class, host to device, interface recipient
REQ_GET = 0xA1                # class, device to host, interface recipient
SET_CUR, GET_CUR, GET_MIN, GET_MAX, GET_DEF = 0x01, 0x81, 0x82, 0x83, 0x87
VS_PROBE_CONTROL, VS_COMMIT_CONTROL = 0x01, 0x02
CT_AE_MODE_CONTROL, CT_EXPOSURE_TIME_ABSOLUTE_CONTROL = 0x02, 0x04
AE_MODE_MANUAL = 0x01
CT_BIT_AE_MODE, CT_BIT_EXPOSURE_ABSOLUTE = 1 << 1, 1 << 3      # the Camera Terminal's bmControls
PROBE_LENGTHS = (26, 34, 48)
CTRL_TIMEOUT_MS = 1000
READ_TIMEOUT_MS = 1000        # one bulk read; raised to 3 frame periods for slow rates
READ_DEADLINE_S = 3.0         # read() gives up when no whole frame arrives in this long
FPS_TOLERANCE = 0.02


# -- descriptors: pure functions ------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameDesc:
    """One VS_FRAME descriptor: its 1-based index, size, frame intervals (100 ns units, fastest
    first; for a continuous range, its min, max and step in `interval_range`) and buffer size."""

    index: int
    width: int
    height: int
    intervals: tuple[int, ...]
    max_buffer_bytes: int = 0
    default_interval: int = 0
    interval_range: tuple[int, int, int] | None = None

    @property
    def name(self) -> str:
        return f"{self.width}x{self.height}"


@dataclass(frozen=True)
class FormatDesc:
    """One VS_FORMAT descriptor: 1-based index, kind ("yuyv" or "mjpeg") and its frames."""

    index: int
    kind: str
    frames: tuple[FrameDesc, ...]


@dataclass(frozen=True)
class VideoControl:
    """What the VC interface says: its number, bcdUVC, dwClockFrequency, the Camera Terminal."""

    interface: int
    bcd_uvc: int
    clock_hz: int
    camera_terminal: int | None = None
    camera_controls: int = 0


@dataclass(frozen=True)
class StreamingInterface:
    """A bulk VS interface: its number, bulk IN endpoint, formats (the ones this driver reads),
    and the kinds of formats it offers but this driver does not read."""

    interface: int
    endpoint: int
    formats: tuple[FormatDesc, ...]
    other_formats: int = 0


def _descriptors(blob: bytes):
    """(subtype, bytes) of each CS_INTERFACE descriptor in `blob`; others and garbage skipped."""
    i = 0
    while i + 3 <= len(blob):
        length = blob[i]
        if length < 3 or i + length > len(blob):
            break
        if blob[i + 1] == CS_INTERFACE:
            yield blob[i + 2], blob[i:i + length]
        i += length


def _u16(b: bytes, o: int) -> int:
    return int.from_bytes(b[o:o + 2], "little")


def _u32(b: bytes, o: int) -> int:
    return int.from_bytes(b[o:o + 4], "little")


def parse_vc(interface: int, blob: bytes) -> VideoControl:
    """The VC_HEADER and Camera Terminal of a VC interface's class-specific descriptors."""
    bcd, clock, ct, controls = 0x0100, 0, None, 0
    for subtype, d in _descriptors(blob):
        if subtype == VC_HEADER and len(d) >= 11:
            bcd, clock = _u16(d, 3), _u32(d, 7)
        elif subtype == VC_INPUT_TERMINAL and len(d) >= 8 and _u16(d, 4) == ITT_CAMERA and ct is None:
            ct = d[3]
            if len(d) >= 15:
                size = d[14]
                controls = int.from_bytes(d[15:15 + size], "little")
    return VideoControl(interface, bcd, clock, ct, controls)


def _frame(d: bytes) -> FrameDesc | None:
    if len(d) < 26:
        return None
    n = d[25]
    if n == 0 and len(d) >= 38:                       # continuous: min, max, step
        lo, hi, step = _u32(d, 26), _u32(d, 30), _u32(d, 34)
        return FrameDesc(d[3], _u16(d, 5), _u16(d, 7), (lo,), _u32(d, 17), _u32(d, 21), (lo, hi, step))
    intervals = tuple(sorted(_u32(d, 26 + 4 * k) for k in range(n) if 26 + 4 * k + 4 <= len(d)))
    return FrameDesc(d[3], _u16(d, 5), _u16(d, 7), intervals, _u32(d, 17), _u32(d, 21))


def parse_vs(interface: int, blob: bytes) -> StreamingInterface:
    """The VS_INPUT_HEADER's endpoint and the YUY2 and MJPEG formats with their frames."""
    endpoint = 0
    formats: list[FormatDesc] = []
    other = 0
    current: tuple[int, str] | None = None
    frames: list[FrameDesc] = []

    def close_format() -> None:
        if current is not None:
            formats.append(FormatDesc(current[0], current[1], tuple(frames)))

    for subtype, d in _descriptors(blob):
        if subtype == VS_INPUT_HEADER and len(d) >= 7:
            endpoint = d[6]
        elif subtype in (VS_FORMAT_UNCOMPRESSED, VS_FORMAT_MJPEG) or subtype in (0x0C, 0x10, 0x12):
            close_format()
            current, frames = None, []
            if subtype == VS_FORMAT_UNCOMPRESSED and len(d) >= 21 and bytes(d[5:21]) == GUID_YUY2:
                current = (d[3], "yuyv")
            elif subtype == VS_FORMAT_MJPEG and len(d) >= 4:
                current = (d[3], "mjpeg")
            else:
                other += 1
        elif subtype in (VS_FRAME_UNCOMPRESSED, VS_FRAME_MJPEG) and current is not None:
            f = _frame(d)
            if f is not None and f.intervals:
                frames.append(f)
    close_format()
    return StreamingInterface(interface, endpoint, tuple(f for f in formats if f.frames), other)


def _extra(intf: Any) -> bytes:
    """An interface's class-specific bytes: its own extra plus its endpoints' (libusb files the
    descriptors after an endpoint under that endpoint)."""
    out = bytes(intf.extra_descriptors or b"")
    for ep in intf:
        out += bytes(ep.extra_descriptors or b"")
    return out


def bulk_streaming_interface(dev: Any) -> tuple[Any, Any] | None:
    """(VC interface, VS interface) of a UVC device whose first VS interface streams over bulk
    (one alternate setting with a bulk IN endpoint), or None (isochronous, or not UVC)."""
    import usb.util

    cfg = next(iter(dev))                                 # the first configuration: UVC devices have one
    alts: dict[int, list[Any]] = {}
    for intf in cfg:
        alts.setdefault(intf.bInterfaceNumber, []).append(intf)
    vc = next((a[0] for a in alts.values() if (a[0].bInterfaceClass, a[0].bInterfaceSubClass)
               == (UVC_CLASS, SC_VIDEOCONTROL)), None)
    for number in sorted(alts):
        first = alts[number][0]
        if (first.bInterfaceClass, first.bInterfaceSubClass) != (UVC_CLASS, SC_VIDEOSTREAMING):
            continue
        if len(alts[number]) != 1:
            return None                                   # isochronous: alt 0 has no bandwidth
        bulk_in = [ep for ep in first if usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
                   and usb.util.endpoint_direction(ep.bEndpointAddress) == usb.util.ENDPOINT_IN]
        return (vc, first) if bulk_in and vc is not None else None
    return None


def _has_active(dev: Any) -> bool:
    import usb.core

    try:
        dev.get_active_configuration()
        return True
    except usb.core.USBError:
        return False


def select_format(vs: StreamingInterface, url: DeviceURL) -> tuple[FormatDesc, FrameDesc, int]:
    """(format, frame, interval) for the URL's ``mode`` and ``fps``: YUY2 when the device has it
    (MJPEG only when not), the largest size by default, its fastest interval by default."""
    by_kind = {f.kind: f for f in reversed(vs.formats)}   # the first of each kind
    fmt = by_kind.get("yuyv") or by_kind.get("mjpeg")
    if fmt is None:
        raise NotSupported(f"camera {url.text}: the UVC camera offers neither YUY2 nor MJPEG frames "
                           f"({vs.other_formats} other format(s)); open it through v4l2:///dev/videoN")
    sizes = ", ".join(f.name for f in fmt.frames)
    if url["mode"] is None:
        frame = max(fmt.frames, key=lambda f: (f.width * f.height, f.width))
    else:
        name = url["mode"].lower().replace("×", "x")
        frame = next((f for f in fmt.frames if f.name == name), None)
        if frame is None:
            raise BadURL(f"camera URL {url.text!r}: mode={url['mode']} is not a {fmt.kind.upper()} size of this "
                         f"camera; use one of {sizes}")
    want = url["fps"]
    if want is None:
        return fmt, frame, min(frame.intervals)
    interval = 1e7 / want
    if frame.interval_range is not None:
        lo, hi, step = frame.interval_range
        if lo * (1 - FPS_TOLERANCE) <= interval <= hi * (1 + FPS_TOLERANCE):
            k = round((min(max(interval, lo), hi) - lo) / step) if step else 0
            return fmt, frame, min(hi, lo + k * step)
        rates = f"{1e7 / hi:.3g}-{1e7 / lo:.3g}"
    else:
        for iv in frame.intervals:
            if abs(1e7 / iv - want) <= FPS_TOLERANCE * want:
                return fmt, frame, iv
        rates = ", ".join(f"{1e7 / iv:.3g}" for iv in frame.intervals)
    raise BadURL(f"camera URL {url.text!r}: fps={want:g} is not a {frame.name} rate of this camera; use {rates}")


def probe_length(bcd_uvc: int) -> int:
    """The VS_PROBE/COMMIT length the UVC version says: 26 (1.0), 34 (1.1), 48 (1.5)."""
    return 26 if bcd_uvc < 0x0110 else 34 if bcd_uvc < 0x0150 else 48


def pack_probe(length: int, *, format_index: int, frame_index: int, interval: int, hint: int = 1) -> bytes:
    """A VS_PROBE_CONTROL of `length` bytes asking for that format, frame and interval."""
    out = bytearray(length)
    out[0:2] = hint.to_bytes(2, "little")
    out[2], out[3] = format_index, frame_index
    out[4:8] = int(interval).to_bytes(4, "little")
    return bytes(out)


def unpack_probe(data: bytes) -> dict[str, int]:
    """The fields of a probe/commit control the driver uses."""
    d = bytes(data)
    out = {"hint": _u16(d, 0), "format_index": d[2], "frame_index": d[3], "interval": _u32(d, 4),
           "max_video_frame_size": _u32(d, 18), "max_payload_transfer_size": _u32(d, 22)}
    if len(d) >= 34:
        out.update(clock_hz=_u32(d, 26), framing=d[30])
    return out


# -- payloads and frames: pure functions ---------------------------------------------------------------


@dataclass
class Completed:
    """A reassembled frame: its number in the stream, bytes, first payload's arrival, PTS."""

    index: int
    data: bytes
    t_first_ns: int
    pts: int | None


class UvcReassembler:
    """UVC bulk payloads in (one per `feed`), whole frames out (hal.md §2.3's rules).

    Not `hal.camera.ps3eye.Reassembler`: that one walks fixed 2048-byte payloads inside a 16 KiB
    read, requires the PS3 Eye's 12-byte header with PTS, and knows only fixed-size frames; a UVC
    bulk payload is one whole transfer of any length, its header 2..255 bytes with PTS optional,
    and an MJPEG frame has no fixed size.

    `kind` "yuyv": a frame is kept only with exactly `frame_bytes` (and is complete as soon as it
    has them, for devices without EOF); "mjpeg": up to `frame_bytes`, validated by the decoder.
    A frame with an ERR payload or a malformed header is dropped. Every frame start gets the next
    index, kept or not, so a drop leaves a gap.
    """

    def __init__(self, kind: str, frame_bytes: int) -> None:
        self.kind = kind
        self.frame_bytes = frame_bytes
        self.index = -1
        self.frames = 0
        self.dropped = 0
        self.bad_payloads = 0
        self._fid: int | None = None
        self._collecting = False
        self._bad = False
        self._buf = bytearray()
        self._t_first_ns = 0
        self._pts: int | None = None

    def _finish(self, out: list[Completed]) -> None:
        self._collecting = False
        ok = not self._bad and (len(self._buf) == self.frame_bytes if self.kind == "yuyv" else len(self._buf) > 0)
        if ok:
            out.append(Completed(self.index, bytes(self._buf), self._t_first_ns, self._pts))
            self.frames += 1
        else:
            self.dropped += 1
        self._buf = bytearray()

    def restart(self) -> None:
        """The stream was restarted (a cleared stall): a frame being collected is lost, and the
        next payload starts a frame whatever its FID."""
        if self._collecting:
            self._collecting = False
            self.dropped += 1
        self._fid = None
        self._buf = bytearray()

    def drop(self) -> None:
        """Count a kept frame as dropped after all (an MJPEG frame that did not decode)."""
        self.frames -= 1
        self.dropped += 1

    def feed(self, payload: bytes | memoryview, t_ns: int) -> list[Completed]:
        out: list[Completed] = []
        p = memoryview(payload)
        if len(p) == 0:
            return out                                # zero-length payloads are allowed
        hle = p[0]
        if hle < 2 or hle > len(p):
            self.bad_payloads += 1
            self._bad = True
            return out
        info = p[1]
        fid = info & FID
        if fid != self._fid:
            if self._collecting:                      # the previous frame never saw its EOF
                self._finish(out)
            self._fid = fid
            self.index += 1
            self._collecting, self._bad, self._t_first_ns = True, False, t_ns
            self._buf = bytearray()
            self._pts = _u32(bytes(p[2:6]), 0) if info & PTS and hle >= 6 else None
        elif not self._collecting:                    # more of a frame already ended
            if len(p) > hle:
                self.bad_payloads += 1
            return out
        if info & ERR:
            self.bad_payloads += 1
            self._bad = True
        body = p[hle:]
        if len(self._buf) + len(body) > self.frame_bytes:
            self._bad = True
        elif not self._bad:
            self._buf += body
        if info & EOF or (self.kind == "yuyv" and not self._bad and len(self._buf) == self.frame_bytes):
            self._finish(out)
        return out


def decode_mjpeg(data: bytes) -> np.ndarray | None:
    """H×W×3 BGR of a JPEG frame, or None when it is not one (no SOI/EOI, or it does not decode)."""
    if len(data) < 4 or data[:2] != b"\xff\xd8" or b"\xff\xd9" not in data[-16:]:
        return None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None or image.ndim != 3:
        return None
    return image


# -- the camera -------------------------------------------------------------------------------------------


def _errno(exc: BaseException) -> int | None:
    from hal.camera.usb import usb_errno

    return usb_errno(exc)


@dataclass
class Settings:
    """What was negotiated and programmed (and read back)."""

    format: FormatDesc
    frame: FrameDesc
    interval: int
    probe: bytes = b""
    payload_bytes: int = 0
    frame_bytes: int = 0
    exposure_us: float | None = None
    extra: dict = field(default_factory=dict)

    @property
    def fps(self) -> float:
        return round(1e7 / self.interval, 3)


class UvcBulkCamera(CameraBase):
    """One bulk-streaming UVC camera, opened from its `usb.core.Device` (module docstring)."""

    def __init__(self, dev: Any, url: DeviceURL, clock: Clock, *, threaded: bool | None = None) -> None:
        self.device = dev
        self.url = url.text
        self.clock = clock
        self.simulated = url["backend"] == "sim"
        self.threaded = (not self.simulated) if threaded is None else bool(threaded)
        self.paced = not self.simulated
        for name, default in (("gain", None), ("wb", None), ("pixel_format", None), ("trigger", "off")):
            if url[name] != default:
                raise BadURL(f"camera URL {url.text!r}: {name}= is not an option of UVC bulk cameras; they take "
                             f"mode, fps and exposure")
        self._url = url
        self._detached: list[int] = []
        self._claimed: list[int] = []
        self._streaming = False
        self._closed = False
        self._reassembler: UvcReassembler | None = None
        self._ready: list[Completed] = []
        self._reader: Any = None          # hal.camera.usb.NewestReader, with a real camera
        self.stalls = 0

    @property
    def frames(self) -> int:
        return self._reassembler.frames if self._reassembler else 0

    @property
    def dropped(self) -> int:
        return self._reassembler.dropped if self._reassembler else 0

    @property
    def bad_payloads(self) -> int:
        return self._reassembler.bad_payloads if self._reassembler else 0

    @classmethod
    def open_device(cls, dev: Any, url: DeviceURL, clock: Clock | None = None, *,
                    threaded: bool | None = None) -> UvcBulkCamera:
        cam = cls(dev, url, clock or SystemClock(), threaded=threaded)
        try:
            cam._open()
        except BaseException:
            cam.close()
            raise
        return cam

    # -- USB plumbing ------------------------------------------------------------------------------

    def _fail(self, exc: BaseException, doing: str) -> DeviceError:
        from hal.camera.usb import usb_failure

        return usb_failure(self.url, exc, doing, KERNEL_DRIVER, {
            errno.EOVERFLOW: "the camera sent more than the negotiated dwMaxPayloadTransferSize; it is not usable "
                             "over pyusb, use v4l2://"})

    def _get(self, request: int, selector: int, index: int, length: int, doing: str) -> bytes:
        import usb.core

        try:
            got = bytes(self.device.ctrl_transfer(REQ_GET, request, selector << 8, index, length, CTRL_TIMEOUT_MS))
        except usb.core.USBError as exc:
            raise self._fail(exc, doing) from exc
        if len(got) != length:
            raise DeviceError(f"camera {self.url}: {doing} returned {len(got)} of {length} bytes; replug the camera")
        return got

    def _set(self, selector: int, index: int, data: bytes, doing: str) -> None:
        import usb.core

        try:
            self.device.ctrl_transfer(REQ_SET, SET_CUR, selector << 8, index, data, CTRL_TIMEOUT_MS)
        except usb.core.USBError as exc:
            raise self._fail(exc, doing) from exc

    # -- open / configure ----------------------------------------------------------------------------

    def _claim(self, numbers: list[int]) -> None:
        import usb.core
        import usb.util

        dev = self.device
        for number in numbers:
            try:
                if dev.is_kernel_driver_active(number):
                    dev.detach_kernel_driver(number)
                    self._detached.append(number)
            except NotImplementedError:
                pass
            except usb.core.USBError as exc:
                raise self._fail(exc, f"detaching its kernel driver {KERNEL_DRIVER}") from exc
        for number in numbers:
            try:
                usb.util.claim_interface(dev, number)
                self._claimed.append(number)
            except usb.core.USBError as exc:
                raise self._fail(exc, f"claiming its interface {number}") from exc

    def _open(self) -> None:
        import usb.core
        import usb.util

        url = self._url
        try:
            if not _has_active(self.device):
                self.device.set_configuration()
            found = bulk_streaming_interface(self.device)
        except usb.core.USBError as exc:
            raise self._fail(exc, "reading its descriptors") from exc
        if found is None:
            raise NotSupported(f"camera {self.url}: no bulk video-streaming interface; open it through "
                               f"v4l2:///dev/videoN")
        vc_intf, vs_intf = found
        self.vc = parse_vc(vc_intf.bInterfaceNumber, _extra(vc_intf))
        self.vs = parse_vs(vs_intf.bInterfaceNumber, _extra(vs_intf))
        if not self.vs.endpoint:
            eps = [ep.bEndpointAddress for ep in vs_intf if ep.bEndpointAddress & 0x80]
            self.vs = StreamingInterface(self.vs.interface, eps[0], self.vs.formats, self.vs.other_formats)
        fmt, frame, interval = select_format(self.vs, url)
        self.settings = Settings(fmt, frame, interval)
        self._claim([self.vc.interface, self.vs.interface])
        if url["exposure"] is not None:
            self._set_exposure(url["exposure"])
        self._negotiate()
        s = self.settings
        self.size = (frame.width, frame.height)
        self.fps = s.fps
        self._reassembler = UvcReassembler(fmt.kind, s.frame_bytes)
        self._buffer = usb.util.create_buffer(s.payload_bytes)
        self._read_timeout_ms = max(READ_TIMEOUT_MS, round(3e3 / s.fps))
        self._streaming = True
        if self.threaded:
            from hal.camera.usb import NewestReader

            self._reader = NewestReader(self._decoded, f"uvcbulk {self.url}", self.url,
                                        READ_DEADLINE_S).start()

    def _probe_lengths(self) -> list[int]:
        first = probe_length(self.vc.bcd_uvc)
        return [first] + [n for n in (48, 34, 26) if n != first]

    def _negotiate(self) -> None:
        """SET_CUR/GET_CUR(PROBE) until a length the device takes, check, SET_CUR(COMMIT)."""
        s, vs = self.settings, self.vs.interface
        want = {"format_index": s.format.index, "frame_index": s.frame.index, "interval": s.interval}
        got = None
        stalled: list[int] = []
        for length in self._probe_lengths():
            try:
                self._set(VS_PROBE_CONTROL, vs, pack_probe(length, **want), f"setting the {length}-byte probe")
                got = self._get(GET_CUR, VS_PROBE_CONTROL, vs, length, f"reading the {length}-byte probe")
                break
            except DeviceError as exc:
                if _errno(exc.__cause__) != errno.EPIPE:
                    raise
                stalled.append(length)
                logger.info("%s: the camera stalls a %d-byte probe; trying another length", self.url, length)
        if got is None:
            raise DeviceError(f"camera {self.url}: the camera stalls the stream probe at every length "
                              f"({', '.join(map(str, stalled))} bytes); replug it, or use v4l2://")
        p = unpack_probe(got)
        if (p["format_index"], p["frame_index"]) != (s.format.index, s.frame.index):
            raise DeviceError(f"camera {self.url}: the camera answered the probe for {s.format.kind.upper()} "
                              f"{s.frame.name} (format {s.format.index}, frame {s.frame.index}) with format "
                              f"{p['format_index']} frame {p['frame_index']}; choose another mode=")
        if p["interval"] and p["interval"] != s.interval:
            logger.warning("%s: the camera chose %.3g fps instead of %.3g", self.url, 1e7 / p["interval"], s.fps)
            s.interval = p["interval"]
        self._set(VS_COMMIT_CONTROL, vs, got, "committing the stream format")
        s.probe = got
        frame_bytes = p["max_video_frame_size"] or s.frame.max_buffer_bytes
        if s.format.kind == "yuyv":
            frame_bytes = s.frame.width * s.frame.height * 2
        s.frame_bytes = frame_bytes or s.frame.width * s.frame.height * 2
        payload = p["max_payload_transfer_size"]
        if not payload:
            payload = s.frame_bytes + 12
            logger.warning("%s: dwMaxPayloadTransferSize is 0; reading whole-frame payloads of %d bytes",
                           self.url, payload)
        s.payload_bytes = payload
        s.extra.update(probe_bytes=len(got), probe_stalled=stalled, clock_hz=p.get("clock_hz") or self.vc.clock_hz)

    def _set_exposure(self, exposure_us: float) -> None:
        ct, vc = self.vc.camera_terminal, self.vc.interface
        if ct is None or not (self.vc.camera_controls & CT_BIT_AE_MODE
                              and self.vc.camera_controls & CT_BIT_EXPOSURE_ABSOLUTE):
            raise NotSupported(f"camera {self.url}: the camera has no manual exposure control (Camera Terminal "
                               f"AE mode and absolute exposure time); leave out exposure=")
        index = ct << 8 | vc
        units = max(1, round(exposure_us / 100))
        limits = []
        for req in (GET_MIN, GET_MAX):
            try:
                limits.append(_u32(self._get(req, CT_EXPOSURE_TIME_ABSOLUTE_CONTROL, index, 4, "reading exposure"), 0))
            except DeviceError:
                limits = []
                break
        if limits and not limits[0] <= units <= limits[1]:
            raise BadURL(f"camera URL {self.url!r}: exposure={exposure_us:g} µs is outside the camera's "
                         f"{limits[0] * 100}-{limits[1] * 100} µs")
        self._set(CT_AE_MODE_CONTROL, index, bytes([AE_MODE_MANUAL]), "setting manual exposure (AE mode)")
        mode = self._get(GET_CUR, CT_AE_MODE_CONTROL, index, 1, "reading the AE mode")[0]
        if mode != AE_MODE_MANUAL:
            raise DeviceError(f"camera {self.url}: AE mode reads back 0x{mode:02X} after writing manual (0x01)")
        self._set(CT_EXPOSURE_TIME_ABSOLUTE_CONTROL, index, units.to_bytes(4, "little"), "setting the exposure time")
        back = _u32(self._get(GET_CUR, CT_EXPOSURE_TIME_ABSOLUTE_CONTROL, index, 4, "reading the exposure time"), 0)
        if back != units:
            raise DeviceError(f"camera {self.url}: exposure time reads back {back * 100} µs after writing "
                              f"{units * 100} µs")
        self.settings.exposure_us = back * 100.0

    # -- streaming ----------------------------------------------------------------------------------

    def _bulk_read(self) -> int:
        """One payload into the buffer; a stall is cleared, the format committed again, retried once."""
        import usb.core

        ep = self.vs.endpoint
        for attempt in (0, 1):
            try:
                return self.device.read(ep, self._buffer, self._read_timeout_ms)
            except usb.core.USBError as exc:
                if _errno(exc) == errno.EPIPE and attempt == 0:
                    logger.warning("%s: endpoint 0x%02X stalled; clearing the halt and restarting", self.url, ep)
                    self.stalls += 1
                    try:
                        self.device.clear_halt(ep)      # which also stops a bulk UVC stream: commit again
                        self.device.ctrl_transfer(REQ_SET, SET_CUR, VS_COMMIT_CONTROL << 8, self.vs.interface,
                                                  self.settings.probe, CTRL_TIMEOUT_MS)
                    except usb.core.USBError as exc2:
                        raise self._fail(exc2, "restarting a stalled stream") from exc2
                    self._reassembler.restart()
                    continue
                if _errno(exc) == errno.EPIPE:
                    raise DeviceError(f"camera {self.url}: endpoint 0x{ep:02X} stalls again after clearing the "
                                      f"halt; replug the camera") from exc
                raise self._fail(exc, "reading frames") from exc
        raise AssertionError("unreachable")

    def _next_completed(self) -> Completed:
        deadline = time.monotonic() + READ_DEADLINE_S
        while not self._ready:
            if self._closed:
                raise DeviceError(f"camera {self.url}: camera is closed")
            n = self._bulk_read()
            self._ready.extend(self._reassembler.feed(memoryview(self._buffer)[:n], self.clock.now_ns()))
            if not self._ready and time.monotonic() > deadline:
                raise DeviceTimeout(f"camera {self.url}: no whole frame in {READ_DEADLINE_S:g} s ({self.dropped} "
                                    f"dropped, {self.bad_payloads} bad payloads); use a USB port of its own")
        return self._ready.pop(0)

    def _decoded(self) -> tuple[Completed, np.ndarray]:
        """The next frame that converts: YUYV always, MJPEG when it decodes (else dropped, counted)."""
        deadline = time.monotonic() + READ_DEADLINE_S
        s = self.settings
        while True:
            done = self._next_completed()
            if s.format.kind == "yuyv":
                return done, yuyv_to_bgr(done.data, s.frame.width, s.frame.height)
            image = decode_mjpeg(done.data)
            if image is not None and image.shape[:2] == (s.frame.height, s.frame.width):
                return done, image
            self._reassembler.drop()
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"camera {self.url}: no MJPEG frame decoded in {READ_DEADLINE_S:g} s")

    def read(self) -> Frame:
        if self._closed:
            raise DeviceError(f"camera {self.url}: camera is closed")
        done, image = self._reader.take() if self._reader is not None else self._decoded()
        s = self.settings
        return Frame(image=image, seq=done.index, t_capture_ns=done.t_first_ns,
                     meta={"pts": done.pts, "frames": self.frames, "dropped": self.dropped,
                           "bad_payloads": self.bad_payloads, "format": s.format.kind, "mode": s.frame.name,
                           "fps": s.fps, "payload_bytes": s.payload_bytes, "exposure_us": s.exposure_us,
                           "stalls": self.stalls})

    def close(self) -> None:
        import usb.core
        import usb.util

        if self._closed:
            return
        self._closed = True
        if self._reader is not None:
            self._reader.close(2 * self._read_timeout_ms / 1000)
        steps = []
        if self._streaming:
            steps.append(lambda: self.device.clear_halt(self.vs.endpoint))    # CLEAR_FEATURE(HALT) stops it
        for number in self._claimed:
            steps.append(lambda n=number: usb.util.release_interface(self.device, n))
        for number in self._detached:
            steps.append(lambda n=number: self.device.attach_kernel_driver(n))  # back to uvcvideo
        steps.append(lambda: usb.util.dispose_resources(self.device))
        for step in steps:
            try:
                step()
            except (usb.core.USBError, DeviceError, NotImplementedError) as exc:
                logger.debug("%s: closing: %s", self.url, exc)
