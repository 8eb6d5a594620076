# SPDX-License-Identifier: MIT
"""A simulated bulk-streaming UVC camera behind `hal.usbfake`: ``usb://1209:0002?backend=sim&camera=0``.

It speaks what `hal.camera.uvcbulk` drives, byte for byte: an IAD-style UVC 1.5 device
(class 0xEF/0x02/0x01) with a VC interface 0 (VC_HEADER, a Camera Terminal id 1 with AE mode and
absolute exposure, an Output Terminal id 2) and a VS interface 1 of one alternate setting with bulk
IN endpoint 0x81 (VS_INPUT_HEADER; VS_FORMAT_UNCOMPRESSED YUY2 with 640×480 and 320×240 frames at
30 and 15 fps; VS_FORMAT_MJPEG with the same frames; a colour-matching descriptor), all in the
interfaces' ``extra_descriptors``. ``formats=("mjpeg",)`` gives a camera with MJPEG only.

Probe/commit: SET_CUR/GET_CUR on VS_PROBE_CONTROL and VS_COMMIT_CONTROL of 26 or 34 bytes; a
48-byte request is stalled (``stall_lengths``), as devices that claim UVC 1.5 but implement 1.1
do, so the driver must retry. The device fills in dwMaxVideoFrameSize, dwMaxPayloadTransferSize
(``payload_bytes``, default 16384) and dwClockFrequency, and snaps the interval to the frame's
nearest. ``override_frame`` makes it answer a probe with another frame index. The commit starts
the stream; CLEAR_FEATURE(HALT) on the endpoint stops it (``halts_cleared`` counts them).

Camera Terminal: AE_MODE (1 byte; default 8, aperture priority) and EXPOSURE_TIME_ABSOLUTE
(4 bytes, 100 µs units, 1..3333, default 100); writing the exposure while AE mode is not manual
is stalled (UVC's "wrong state"). In manual mode the image is scaled by exposure / default.

Frames: the simulator's (`hal.camera.simulated`, ``rate=max``, rendered when the driver reads)
resized to the committed size, as YUYV (BT.601 video range) or JPEG, split into payloads of
dwMaxPayloadTransferSize bytes (the last shorter), each with a 12-byte header (EOH|SCR|PTS, FID
toggling per frame, EOF on the last, PTS/SCR in µs of the frame's instant); one payload per bulk
read, and a read shorter than the payload is an overflow (EOVERFLOW), as on the wire.

Faults a test sets (besides `FakeDevice`'s ``unplugged``, ``stalled``, ``kernel_driver``, which
starts as {0, 1}: uvcvideo holds both interfaces): ``error_payload`` / ``lose_payload`` /
``corrupt_jpeg`` (frame numbers with a middle payload flagged ERR / never sent / JPEG bytes
mangled), ``unplug_at`` (a frame number halfway through which the camera goes away),
``stall_at`` (a frame number before which the endpoint stalls once), ``frozen`` (no data).
"""

from __future__ import annotations

import errno
import time
from collections import deque
from typing import Any

import cv2
import numpy as np

from hal.camera.ps3eye import EOF, EOH, ERR, FID, PTS, SCR
from hal.camera.ps3eye_sim import bgr_to_yuyv
from hal.camera.uvcbulk import (
    AE_MODE_MANUAL,
    CS_INTERFACE,
    CT_AE_MODE_CONTROL,
    CT_EXPOSURE_TIME_ABSOLUTE_CONTROL,
    GET_CUR,
    GET_DEF,
    GET_MAX,
    GET_MIN,
    GUID_YUY2,
    ITT_CAMERA,
    REQ_GET,
    REQ_SET,
    SET_CUR,
    VC_HEADER,
    VC_INPUT_TERMINAL,
    VC_OUTPUT_TERMINAL,
    VS_COMMIT_CONTROL,
    VS_FORMAT_MJPEG,
    VS_FORMAT_UNCOMPRESSED,
    VS_FRAME_MJPEG,
    VS_FRAME_UNCOMPRESSED,
    VS_INPUT_HEADER,
    VS_PROBE_CONTROL,
)
from hal.usbfake import (
    ConfigDesc,
    DeviceDesc,
    EndpointDesc,
    FakeDevice,
    InterfaceDesc,
    timeout_error,
    usb_error,
)

__all__ = ["SimUvcBulk", "descriptors"]

SIZES = ((640, 480), (320, 240))
INTERVALS = (333333, 666666)          # 30 and 15 fps
CLOCK_HZ = 48_000_000
DEFAULT_EXPOSURE = 100                # 10 ms in 100 µs units
EXPOSURE_MAX = 3333
HEADER_BYTES = 12
ENDPOINT = 0x81
VC_IF, VS_IF, CT_ID, OT_ID = 0, 1, 1, 2


def _d(subtype: int, body: bytes) -> bytes:
    return bytes([3 + len(body), CS_INTERFACE, subtype]) + body


def _frame_desc(subtype: int, index: int, w: int, h: int) -> bytes:
    size = w * h * 2
    body = bytes([index, 0]) + w.to_bytes(2, "little") + h.to_bytes(2, "little")
    body += (size * 8 * 15).to_bytes(4, "little") + (size * 8 * 30).to_bytes(4, "little") + size.to_bytes(4, "little")
    body += INTERVALS[0].to_bytes(4, "little") + bytes([len(INTERVALS)])
    body += b"".join(iv.to_bytes(4, "little") for iv in INTERVALS)
    return _d(subtype, body)


def descriptors(formats: tuple[str, ...] = ("yuyv", "mjpeg"), bcd_uvc: int = 0x0150) -> tuple[bytes, bytes]:
    """(VC extra, VS extra): the class-specific descriptors of the two interfaces."""
    ct = _d(VC_INPUT_TERMINAL, bytes([CT_ID]) + ITT_CAMERA.to_bytes(2, "little") + bytes([0, 0]) + bytes(6)
            + bytes([3, 0x0A, 0x00, 0x00]))                      # bmControls: AE mode, exposure time absolute
    ot = _d(VC_OUTPUT_TERMINAL, bytes([OT_ID]) + (0x0101).to_bytes(2, "little") + bytes([0, CT_ID, 0]))
    rest = ct + ot
    header = _d(VC_HEADER, bcd_uvc.to_bytes(2, "little") + (12 + 1 + len(rest)).to_bytes(2, "little")
                + CLOCK_HZ.to_bytes(4, "little") + bytes([1, VS_IF]))
    vc = header + rest
    vs_body = b""
    for index, kind in enumerate(formats, start=1):
        if kind == "yuyv":
            vs_body += _d(VS_FORMAT_UNCOMPRESSED, bytes([index, len(SIZES)]) + GUID_YUY2 + bytes([16, 1, 0, 0, 0, 0]))
            vs_body += b"".join(_frame_desc(VS_FRAME_UNCOMPRESSED, i, w, h) for i, (w, h) in enumerate(SIZES, 1))
        else:
            vs_body += _d(VS_FORMAT_MJPEG, bytes([index, len(SIZES), 1, 1, 0, 0, 0, 0]))
            vs_body += b"".join(_frame_desc(VS_FRAME_MJPEG, i, w, h) for i, (w, h) in enumerate(SIZES, 1))
        vs_body += _d(0x0D, bytes([1, 1, 4]))                     # colour matching: BT.709, BT.709, SMPTE 170M
    n = len(formats)
    vs_head_len = 13 + n
    vs_header = _d(VS_INPUT_HEADER, bytes([n]) + (vs_head_len + len(vs_body)).to_bytes(2, "little")
                   + bytes([ENDPOINT, 0, OT_ID, 0, 0, 0, 1]) + bytes(n))
    return vc, vs_header + vs_body


class _HaltSet(set):
    """`FakeDevice.stalled` that tells its device when the host clears a halt (CLEAR_FEATURE)."""

    def __init__(self, device: SimUvcBulk) -> None:
        super().__init__()
        self.device = device

    def discard(self, ep: int) -> None:
        super().discard(ep)
        self.device.halt_cleared(ep)


class SimUvcBulk(FakeDevice):
    """A bulk UVC camera on a simulated bus (module docstring)."""

    descriptor = DeviceDesc(0x1209, 0x0002, bDeviceClass=0xEF, bDeviceSubClass=0x02, bDeviceProtocol=0x01)

    def __init__(self, source: Any = None, *, formats: tuple[str, ...] = ("yuyv", "mjpeg"),
                 payload_bytes: int = 16384, bcd_uvc: int = 0x0150, jpeg_quality: int = 95) -> None:
        super().__init__()
        self.strings = {1: "blobcap", 2: "simulated UVC bulk camera", 3: "SIMUVC0001"}
        vc, vs = descriptors(formats, bcd_uvc)
        self.configuration = ConfigDesc([
            InterfaceDesc(VC_IF, 0x0E, 0x01, extra_descriptors=list(vc)),
            InterfaceDesc(VS_IF, 0x0E, 0x02, endpoints=[EndpointDesc(ENDPOINT, 0x02, 512)],
                          extra_descriptors=list(vs)),
        ])
        self.formats = formats
        self.source = source
        self.payload_bytes = payload_bytes
        self.jpeg_quality = jpeg_quality
        self.stalled = _HaltSet(self)
        self.kernel_driver = {VC_IF, VS_IF}
        self.stall_lengths = {48}
        self.probe_requests: list[tuple[str, int]] = []      # ("set"/"get", length) in order
        self.override_frame: int | None = None
        self.probe = self._fill(self._default())
        self.committed: dict | None = None
        self.ae_mode = 0x08
        self.exposure = DEFAULT_EXPOSURE
        self.streaming = False
        self.halts_cleared = 0
        self.seq = 0
        self.served = 0
        self._queue: deque = deque()
        self.error_payload: set[int] = set()
        self.lose_payload: set[int] = set()
        self.corrupt_jpeg: set[int] = set()
        self.unplug_at: int | None = None
        self.stall_at: int | None = None
        self.frozen = False

    @classmethod
    def from_url(cls, url) -> SimUvcBulk:
        from hal.camera.usb import sim_source

        return cls(sim_source(url, fps=url["fps"] or 30.0))

    # -- probe / commit --------------------------------------------------------------------------

    def _default(self) -> dict:
        return {"hint": 1, "format_index": 1, "frame_index": 1, "interval": INTERVALS[0]}

    def _fill(self, p: dict) -> dict:
        """The device's answer to a probe: indexes clamped, interval snapped, sizes filled in."""
        fmt = p["format_index"] if 1 <= p["format_index"] <= len(self.formats) else 1
        frame = p["frame_index"] if 1 <= p["frame_index"] <= len(SIZES) else 1
        if self.override_frame is not None:
            frame = self.override_frame
        interval = min(INTERVALS, key=lambda iv: abs(iv - (p["interval"] or INTERVALS[0])))
        w, h = SIZES[frame - 1]
        return {"hint": p["hint"], "format_index": fmt, "frame_index": frame, "interval": interval,
                "max_video_frame_size": w * h * 2, "max_payload_transfer_size": self.payload_bytes}

    def _pack(self, p: dict, length: int) -> bytes:
        out = bytearray(length)
        out[0:2] = p["hint"].to_bytes(2, "little")
        out[2], out[3] = p["format_index"], p["frame_index"]
        out[4:8] = p["interval"].to_bytes(4, "little")
        out[18:22] = p["max_video_frame_size"].to_bytes(4, "little")
        out[22:26] = p["max_payload_transfer_size"].to_bytes(4, "little")
        if length >= 34:
            out[26:30] = CLOCK_HZ.to_bytes(4, "little")
            out[30] = 0x03                                       # FID required, EOF present
            out[31] = out[32] = out[33] = 1
        return bytes(out)

    @staticmethod
    def _unpack(d: bytes) -> dict:
        return {"hint": int.from_bytes(d[0:2], "little"), "format_index": d[2], "frame_index": d[3],
                "interval": int.from_bytes(d[4:8], "little")}

    def _stall(self) -> None:
        raise usb_error(errno.EPIPE, "Pipe error")

    def control_out(self, request_type: int, request: int, value: int, index: int, data: bytes) -> int:
        if request_type != REQ_SET or request != SET_CUR:
            self._stall()
        selector = value >> 8
        if index & 0xFF == VS_IF and index >> 8 == 0 and selector in (VS_PROBE_CONTROL, VS_COMMIT_CONTROL):
            self.probe_requests.append(("set" if selector == VS_PROBE_CONTROL else "commit", len(data)))
            if len(data) not in (26, 34, 48) or len(data) in self.stall_lengths:
                self._stall()
            if selector == VS_PROBE_CONTROL:
                self.probe = self._fill(self._unpack(data))
            else:
                self.committed = self._fill(self._unpack(data))
                self.streaming = True
                self._queue.clear()
            return len(data)
        if index == (CT_ID << 8 | VC_IF):
            if selector == CT_AE_MODE_CONTROL and len(data) == 1 and data[0] in (1, 2, 4, 8):
                self.ae_mode = data[0]
                return 1
            if selector == CT_EXPOSURE_TIME_ABSOLUTE_CONTROL and len(data) == 4:
                units = int.from_bytes(data, "little")
                if self.ae_mode not in (AE_MODE_MANUAL, 0x04) or not 1 <= units <= EXPOSURE_MAX:
                    self._stall()                                # wrong state / out of range
                self.exposure = units
                return 4
        self._stall()
        raise AssertionError("unreachable")

    def control_in(self, request_type: int, request: int, value: int, index: int, length: int) -> bytes:
        if request_type != REQ_GET:
            self._stall()
        selector = value >> 8
        if index & 0xFF == VS_IF and index >> 8 == 0 and selector in (VS_PROBE_CONTROL, VS_COMMIT_CONTROL):
            self.probe_requests.append(("get", length))
            if length not in (26, 34, 48) or length in self.stall_lengths:
                self._stall()
            if request in (GET_CUR, GET_DEF, GET_MIN, GET_MAX):
                p = self.probe if selector == VS_PROBE_CONTROL else (self.committed or self.probe)
                return self._pack(p if request == GET_CUR else self._fill(self._default()), length)
        if index == (CT_ID << 8 | VC_IF):
            if selector == CT_AE_MODE_CONTROL and length == 1 and request in (GET_CUR, GET_DEF):
                return bytes([self.ae_mode if request == GET_CUR else 0x08])
            if selector == CT_EXPOSURE_TIME_ABSOLUTE_CONTROL and length == 4:
                v = {GET_CUR: self.exposure, GET_MIN: 1, GET_MAX: EXPOSURE_MAX, GET_DEF: DEFAULT_EXPOSURE}.get(request)
                if v is not None:
                    return v.to_bytes(4, "little")
        self._stall()
        raise AssertionError("unreachable")

    def halt_cleared(self, ep: int) -> None:
        if ep == ENDPOINT:
            self.halts_cleared += 1
            self.streaming = False                               # CLEAR_FEATURE(HALT) ends a bulk UVC stream
            self._queue.clear()

    # -- frames -------------------------------------------------------------------------------------

    @property
    def frame_size(self) -> tuple[int, int]:
        return SIZES[(self.committed or self.probe)["frame_index"] - 1]

    @property
    def kind(self) -> str:
        return self.formats[(self.committed or self.probe)["format_index"] - 1]

    @property
    def fps(self) -> float:
        return 1e7 / (self.committed or self.probe)["interval"]

    def image(self, seq: int) -> np.ndarray:
        w, h = self.frame_size
        img = self.source.render(seq).image
        if img.shape[1] != w or img.shape[0] != h:
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        if self.ae_mode == AE_MODE_MANUAL and self.exposure != DEFAULT_EXPOSURE:
            img = np.clip(img.astype(np.float32) * (self.exposure / DEFAULT_EXPOSURE), 0, 255).astype(np.uint8)
        return img

    def _frame_payloads(self, seq: int) -> list:
        img = self.image(seq)
        if self.kind == "yuyv":
            data = bgr_to_yuyv(img)
        else:
            ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            data = jpg.tobytes()
            if seq in self.corrupt_jpeg:
                data = b"\x00\x00" + data[2:len(data) // 2]      # no SOI, cut short
        body = self.payload_bytes - HEADER_BYTES
        chunks = [data[o:o + body] for o in range(0, len(data), body)]
        pts = round(seq * 1e6 / self.fps)
        middle = len(chunks) // 2
        items: list = []
        for i, chunk in enumerate(chunks):
            if seq in self.lose_payload and i == middle:
                continue
            info = (EOH | SCR | PTS | (seq & 1) * FID | (EOF if i == len(chunks) - 1 else 0)
                    | (ERR if seq in self.error_payload and i == middle else 0))
            scr = (pts & 0xFFFFFFFF).to_bytes(4, "little") + ((pts // 125) & 0x7FF).to_bytes(2, "little")
            items.append(bytes([HEADER_BYTES, info]) + (pts & 0xFFFFFFFF).to_bytes(4, "little") + scr + chunk)
        if self.unplug_at == seq:
            items.insert(len(items) // 2, "unplug")
        if self.stall_at == seq:
            items.insert(0, "stall")
        return items

    def bulk_in(self, endpoint: int, length: int, timeout_ms: int) -> bytes:
        if endpoint != ENDPOINT:
            self._stall()
        if not self.streaming or self.frozen:
            time.sleep(min(timeout_ms, 20) / 1000)
            raise timeout_error()
        if not self._queue:
            self._queue.extend(self._frame_payloads(self.seq))
            self.seq += 1
            self.served += 1
        item = self._queue.popleft()
        if item == "unplug":
            self.unplugged = True
            raise usb_error(errno.ENODEV, "No such device (it may have been disconnected)")
        if item == "stall":
            self.stalled.add(endpoint)
            self._stall()
        if len(item) > length:
            raise usb_error(errno.EOVERFLOW, "Overflow")
        return item
