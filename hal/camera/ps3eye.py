# SPDX-License-Identifier: MIT
"""The PS3 Eye (OV534 bridge, OV7725 sensor) over pyusb: ``usb://1415:2000[?mode=320x240&fps=187&...]``.

Opened by `hal.camera.usb.UsbCamera` (which finds the device); options are declared there:
``mode`` 320x240 or 640x480 (default 640x480), ``fps`` one of the mode's rates (default its
highest), ``exposure`` µs, ``gain`` 0-63, ``wb`` "R,G,B" 0-255. Auto exposure, auto gain, auto
white balance and auto frame rate are always off, so that a colour model learnt on this camera
stays valid; every setting is read back after writing and a mismatch is a `DeviceError` naming
the register.

Protocol (register values are facts from the public drivers: the Linux kernel's
``drivers/media/usb/gspca/ov534.c`` and inspirit/PS3EYEDriver ``src/ps3eye.cpp`` before it
switched to Bayer output; `../shared/reference/hal.md` §2):

* bridge registers: vendor control requests, bRequest 0x01, wIndex = register, one data byte;
  bmRequestType 0x40 writes, 0xC0 reads;
* sensor registers: through the bridge's SCCB master: write the sub-address (0xF2), the data
  (0xF3), an operation (0xF5: 0x37 three-phase write, 0x33 two-phase write = set the read
  address, 0xF9 two-phase read, whose result is in 0xF4), then poll the status (0xF6: 0x00
  done, 0x03 busy, 0x04 no acknowledge);
* streaming: bridge 0xE0 = 0x00 starts, 0x09 stops; YUYV frames on bulk endpoint 0x81 as fixed
  2048-byte payloads, each with a 12-byte UVC-style header (FID toggles per frame, EOF on the
  last, PTS the same for a frame's payloads, ERR), packed into 16 KiB bulk reads; a frame's
  short last payload ends its bulk transfer.

Frames: the payloads are walked and reassembled by pure functions (`parse_payload_header`,
`Reassembler`); a frame whose byte count is wrong (a lost or bad payload) is dropped and counted,
and its number is skipped, so ``seq`` shows the gap. ``t_capture_ns`` is the injected clock when
the bulk read holding the frame's first payload completed (arrival, as uvcvideo stamps).
``meta`` has ``pts`` and the counters ``frames``, ``dropped``, ``bad_payloads`` (also attributes).

Reading: with a real camera a background thread keeps reading the endpoint (the bridge's FIFO
is small; a consumer busy for a few ms would otherwise lose data) and `read()` returns the
newest frame (``paced`` True; older unread frames are skipped, seq shows it). The simulated
device (``backend=sim``) renders on demand, so it is read in the caller's thread and every frame
is delivered (``paced`` False).

`bench()` measures the driver's own cost per frame at 320×240 on pre-made payloads.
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
from hal.clock import Clock, SystemClock
from hal.errors import BadURL, DeviceError, DeviceTimeout
from hal.url import DeviceURL

__all__ = [
    "MODES",
    "Mode",
    "PS3EyeCamera",
    "PayloadHeader",
    "Rate",
    "Reassembler",
    "bench",
    "exposure_lines",
    "gain_register",
    "parse_payload_header",
    "parse_wb",
    "select_mode",
    "yuyv_to_bgr",
]

logger = logging.getLogger(__name__)

VID_PID = (0x1415, 0x2000)
INTERFACE = 0                 # the video interface; 1 and 2 are the microphone array (snd-usb-audio's)
ENDPOINT = 0x81               # bulk IN
KERNEL_DRIVER = "gspca_ov534"

# -- the bridge (OV534) ---------------------------------------------------------------------------

REQ_TYPE_OUT = 0x40           # vendor, host to device, device recipient
REQ_TYPE_IN = 0xC0            # vendor, device to host, device recipient
REQ_REGISTER = 0x01
CTRL_TIMEOUT_MS = 500

REG_SCCB_ADDRESS = 0xF1       # the sensor's SCCB (I2C) write address
REG_SCCB_SUBADDR = 0xF2
REG_SCCB_WRITE = 0xF3
REG_SCCB_READ = 0xF4
REG_SCCB_OPERATION = 0xF5
REG_SCCB_STATUS = 0xF6
OP_WRITE_3 = 0x37             # address, sub-address, data
OP_WRITE_2 = 0x33             # address, sub-address: sets the address the next read reads
OP_READ_2 = 0xF9              # address, data: reads the sub-address set by OP_WRITE_2
SCCB_OK, SCCB_BUSY, SCCB_NACK = 0x00, 0x03, 0x04
SCCB_POLLS = 10
SENSOR_ADDRESS = 0x42         # OV772x

REG_STREAM = 0xE0             # 0x00 streaming, 0x09 stopped, 0x08 reset
STREAM_ON, STREAM_OFF, BRIDGE_RESET = 0x00, 0x09, 0x08
REG_RATE = 0xE5               # the bridge's part of a frame-rate setting
REG_LED_DIR, REG_LED_OUT, LED_BIT = 0x21, 0x23, 0x80
REG_INDIRECT_ADDR, REG_INDIRECT_DATA = 0x1C, 0x1D   # the video format registers, auto-incrementing
REG_HSIZE_8, REG_VSIZE_8 = 0xC0, 0xC1               # frame width / 8, height / 8

# -- the sensor (OV7725) --------------------------------------------------------------------------

S_GAIN, S_BLUE, S_RED, S_GREEN = 0x00, 0x01, 0x02, 0x03   # AGC gain; AWB channel gains (ov772x.c names)
S_AECH, S_AEC = 0x08, 0x10                              # exposure, lines: high byte, low byte
S_PID, S_VER = 0x0A, 0x0B
S_COM5, S_CLKRC, S_COM7, S_COM8 = 0x0E, 0x11, 0x12, 0x13
S_COM4 = 0x0D
S_AWB_CTRL0, S_DSP_CTRL1 = 0x63, 0x64
COM7_RESET = 0x80
COM5_AUTO_FRAME_RATE = 0x80   # would lengthen frames (and exposure) by itself in low light
COM8_AUTO = 0x0F              # AEC, AWB, AGC enables and fine AEC: manual mode clears them (PS3EYEDriver 0xF0)
AWB_CTRL0_AUTO = 0xC0         # gspca's AWB-off also clears these
DSP_CTRL1_AUTO = 0x03         # gspca's AGC-off also clears these
SENSOR_PID = 0x77             # OV7720/OV7725: PID 0x77, VER 0x20/0x21

SENSOR_NAMES = {S_GAIN: "GAIN", S_BLUE: "BLUE", S_RED: "RED", S_GREEN: "GREEN", S_AECH: "AECH", S_AEC: "AEC",
                S_COM5: "COM5", S_COM4: "COM4", S_CLKRC: "CLKRC", S_COM7: "COM7", S_COM8: "COM8",
                S_AWB_CTRL0: "AWB_CTRL0", S_DSP_CTRL1: "DSP_CTRL1", 0x17: "HSTART", 0x18: "HSIZE", 0x19: "VSTART",
                0x1A: "VSIZE", 0x29: "HOUTSIZE", 0x2C: "VOUTSIZE", 0x65: "DSP_CTRL2"}

# Bridge initialisation (ov534.c bridge_init_772x): clocks, the YUV422 format with 2048-byte
# payloads and UVC headers, 640x480 geometry.
BRIDGE_INIT: tuple[tuple[int, int], ...] = (
    (0xC2, 0x0C), (0x88, 0xF8), (0xC3, 0x69), (0x89, 0xFF), (0x76, 0x03), (0x92, 0x01), (0x93, 0x18),
    (0x94, 0x10), (0x95, 0x10), (0xE2, 0x00), (0xE7, 0x3E), (0x96, 0x00),
    (0x97, 0x20), (0x97, 0x20), (0x97, 0x20), (0x97, 0x0A), (0x97, 0x3F), (0x97, 0x4A), (0x97, 0x20),
    (0x97, 0x15), (0x97, 0x0B),
    (0x8E, 0x40), (0x1F, 0x81), (0x34, 0x05), (0xE3, 0x04), (0x88, 0x00), (0x89, 0x00), (0x76, 0x00),
    (0xE7, 0x2E), (0x31, 0xF9), (0x25, 0x42), (0x21, 0xF0),
    (0x1C, 0x00), (0x1D, 0x40),              # indirect 0: format YUV422
    (0x1D, 0x02), (0x1D, 0x00),              # payload size 0x0200 * 4 = 2048 bytes
    (0x1D, 0x02), (0x1D, 0x58), (0x1D, 0x00),  # frame size 0x025800 * 4 = 614400 bytes
    (0x1C, 0x0A), (0x1D, 0x08), (0x1D, 0x0E),  # UVC payload headers on
    (0x8D, 0x1C), (0x8E, 0x80), (0xE5, 0x04),
    (0xC0, 0x50), (0xC1, 0x3C), (0xC2, 0x0C),
)

# Sensor initialisation (ov534.c sensor_init_772x). It leaves every automatic control on
# (COM8 0xFF); `_apply_settings` then switches them off. The repeated CLKRC writes are the
# original's way of waiting after the reset.
SENSOR_INIT: tuple[tuple[int, int], ...] = (
    (0x12, 0x80), *((0x11, 0x01),) * 11,
    (0x3D, 0x03), (0x17, 0x26), (0x18, 0xA0), (0x19, 0x07), (0x1A, 0xF0), (0x32, 0x00), (0x29, 0xA0),
    (0x2C, 0xF0), (0x65, 0x20), (0x11, 0x01), (0x42, 0x7F), (0x63, 0xAA), (0x64, 0xFF), (0x66, 0x00),
    (0x13, 0xF0), (0x0D, 0x41), (0x0F, 0xC5), (0x14, 0x11),
    (0x22, 0x7F), (0x23, 0x03), (0x24, 0x40), (0x25, 0x30), (0x26, 0xA1), (0x2A, 0x00), (0x2B, 0x00),
    (0x6B, 0xAA), (0x13, 0xFF),
    (0x90, 0x05), (0x91, 0x01), (0x92, 0x03), (0x93, 0x00), (0x94, 0x60), (0x95, 0x3C), (0x96, 0x24),
    (0x97, 0x1E), (0x98, 0x62), (0x99, 0x80), (0x9A, 0x1E), (0x9B, 0x08), (0x9C, 0x20), (0x9E, 0x81),
    (0xA6, 0x07), (0x7E, 0x0C), (0x7F, 0x16), (0x80, 0x2A), (0x81, 0x4E), (0x82, 0x61), (0x83, 0x6F),
    (0x84, 0x7B), (0x85, 0x86), (0x86, 0x8E), (0x87, 0x97), (0x88, 0xA4), (0x89, 0xAF), (0x8A, 0xC5),
    (0x8B, 0xD7), (0x8C, 0xE8), (0x8D, 0x20),
    (0x0C, 0x90), (0x2B, 0x00), (0x22, 0x7F), (0x23, 0x03), (0x11, 0x01), (0x0C, 0xD0), (0x64, 0xFF),
    (0x0D, 0x41), (0x14, 0x41), (0x0E, 0xCD), (0xAC, 0xBF), (0x8E, 0x00), (0x0C, 0xD0),
)


@dataclass(frozen=True)
class Rate:
    """One frame rate of a mode: sensor CLKRC (0x11), COM4 (0x0D, the PLL) and bridge 0xE5."""

    fps: float
    clkrc: int
    com4: int
    bridge_e5: int


@dataclass(frozen=True)
class Mode:
    """A frame size: its start tables, its rates (highest first) and its rows per frame with
    blanking (ov772x.c's window sizes: VGA 510, QVGA 278), which sets the line time exposure is
    counted in."""

    width: int
    height: int
    rows: int
    bridge_start: tuple[tuple[int, int], ...]
    sensor_start: tuple[tuple[int, int], ...]
    rates: tuple[Rate, ...]

    @property
    def name(self) -> str:
        return f"{self.width}x{self.height}"

    @property
    def frame_bytes(self) -> int:
        return self.width * self.height * 2            # YUYV: 2 bytes per pixel

    def line_us(self, fps: float) -> float:
        return 1e6 / (fps * self.rows)


def _bridge_start(frame_bytes: int, width: int, height: int) -> tuple[tuple[int, int], ...]:
    quads = frame_bytes // 4                             # the bridge counts the frame in 4-byte words
    return ((0x1C, 0x00), (0x1D, 0x40), (0x1D, 0x02), (0x1D, 0x00),
            (0x1D, quads >> 16 & 0xFF), (0x1D, quads >> 8 & 0xFF), (0x1D, quads & 0xFF),
            (REG_HSIZE_8, width // 8), (REG_VSIZE_8, height // 8))


# The YUYV-era tables (PS3EYEDriver at 5267d75, = ov534.c for 640x480; ov534.c stops 320x240 at
# 125 fps). Left out: 205 fps ("video is partly corrupt"), and the 75 fps VGA rate PS3EYEDriver
# added with Bayer output, whose YUYV stream (46 MB/s) would exceed what USB 2.0 bulk carries.
MODES: dict[str, Mode] = {
    "640x480": Mode(640, 480, 510, _bridge_start(640 * 480 * 2, 640, 480),
                    ((0x12, 0x00), (0x17, 0x26), (0x18, 0xA0), (0x19, 0x07), (0x1A, 0xF0), (0x29, 0xA0),
                     (0x2C, 0xF0), (0x65, 0x20)),
                    (Rate(60, 0x01, 0xC1, 0x04), Rate(50, 0x01, 0x41, 0x02), Rate(40, 0x02, 0xC1, 0x04),
                     Rate(30, 0x04, 0x81, 0x02), Rate(15, 0x03, 0x41, 0x04))),
    "320x240": Mode(320, 240, 278, _bridge_start(320 * 240 * 2, 320, 240),
                    ((0x12, 0x40), (0x17, 0x3F), (0x18, 0x50), (0x19, 0x03), (0x1A, 0x78), (0x29, 0x50),
                     (0x2C, 0x78), (0x65, 0x2F)),
                    (Rate(187, 0x01, 0x81, 0x02), Rate(150, 0x01, 0xC1, 0x04), Rate(137, 0x02, 0xC1, 0x02),
                     Rate(125, 0x02, 0x81, 0x02), Rate(100, 0x02, 0xC1, 0x04), Rate(75, 0x03, 0xC1, 0x04),
                     Rate(60, 0x04, 0xC1, 0x04), Rate(50, 0x02, 0x41, 0x04), Rate(37, 0x03, 0x41, 0x04),
                     Rate(30, 0x04, 0x41, 0x04))),
}
DEFAULT_MODE = "640x480"
FPS_TOLERANCE = 0.02
DEFAULT_EXPOSURE_LINES = 240  # gspca's default exposure 120, which it doubles into AEC
DEFAULT_GAIN = 20             # gspca's and PS3EYEDriver's default


# -- settings: pure functions --------------------------------------------------------------------


def select_mode(url: DeviceURL) -> tuple[Mode, Rate]:
    """The mode and rate `url` asks for (``mode``, ``fps``); BadURL naming what there is."""
    name = url["mode"] or DEFAULT_MODE
    mode = MODES.get(name.lower().replace("×", "x"))
    if mode is None:
        raise BadURL(f"camera URL {url.text!r}: mode={name} is not a PS3 Eye mode; use mode=320x240 or mode=640x480")
    want = url["fps"]
    if want is None:
        return mode, mode.rates[0]
    for rate in mode.rates:
        if abs(rate.fps - want) <= FPS_TOLERANCE * want:
            return mode, rate
    rates = ", ".join(f"{r.fps:g}" for r in mode.rates)
    raise BadURL(f"camera URL {url.text!r}: fps={want:g} is not a {mode.name} rate of the PS3 Eye; use one of {rates}")


def exposure_lines(exposure_us: float | None, mode: Mode, fps: float, url: str = "") -> int:
    """AEC value (sensor lines, 1..rows) for `exposure_us`; None gives the default. BadURL when
    it is longer than the frame period (the sensor would stretch frames to fit it)."""
    if exposure_us is None:
        return min(DEFAULT_EXPOSURE_LINES, mode.rows)
    period_us = 1e6 / fps
    if exposure_us > period_us * (1 + 1e-9):
        raise BadURL(f"camera URL {url!r}: exposure={exposure_us:g} µs is longer than the frame period "
                     f"{period_us:.0f} µs at {fps:g} fps; lower exposure or fps")
    return max(1, min(mode.rows, round(exposure_us / mode.line_us(fps))))


def gain_register(gain: float | None, url: str = "") -> int:
    """OV7725 GAIN register for gain 0-63 (gspca's mapping: bits 5:4 pick the ×2^n stage, bits
    3:0 the 1+n/16 fine step). BadURL outside 0-63 or not whole."""
    value = DEFAULT_GAIN if gain is None else gain
    if value != int(value) or not 0 <= value <= 63:
        raise BadURL(f"camera URL {url!r}: gain={value:g} is not a PS3 Eye gain; use a whole number 0-63")
    value = int(value)
    return (value & 0x0F) | (0x00, 0x30, 0x70, 0xF0)[value >> 4]


def gain_factor(register: int) -> float:
    """The analogue gain a GAIN register value gives: (1 + fine/16) × 2^(set high bits)."""
    return (1 + (register & 0x0F) / 16) * 2 ** (register >> 4).bit_count()


def parse_wb(text: str | None, url: str = "") -> tuple[int, int, int] | None:
    """(R, G, B) white-balance gains 0-255 from ``"R,G,B"``; None keeps the sensor's reset gains."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(0 <= v <= 255 for v in values):
        raise BadURL(f"camera URL {url!r}: wb={text} is not three gains R,G,B of 0-255, e.g. wb=128,128,128")
    return values  # type: ignore[return-value]


# -- payloads and frames: pure functions ----------------------------------------------------------

HEADER_BYTES = 12
PAYLOAD_BYTES = 2048
READ_BYTES = 16384
FID, EOF, PTS, SCR, ERR, EOH = 0x01, 0x02, 0x04, 0x08, 0x40, 0x80


@dataclass(frozen=True, slots=True)
class PayloadHeader:
    """A payload's header: its length, frame id bit, end of frame, PTS (None when absent), error."""

    length: int
    fid: int
    eof: bool
    pts: int | None
    error: bool


def parse_payload_header(payload: bytes | memoryview) -> PayloadHeader | None:
    """The header of one payload, or None when it is not a valid PS3 Eye header (the bridge
    always sends 12 bytes; anything else is line noise or a payload cut short)."""
    if len(payload) < HEADER_BYTES or payload[0] != HEADER_BYTES:
        return None
    info = payload[1]
    pts = int.from_bytes(payload[2:6], "little") if info & PTS else None
    return PayloadHeader(HEADER_BYTES, info & FID, bool(info & EOF), pts, bool(info & ERR))


@dataclass
class Completed:
    """A reassembled frame: its number in the stream, YUYV bytes, arrival of its first payload."""

    index: int
    data: bytearray
    t_first_ns: int
    pts: int | None


class Reassembler:
    """Payloads in, whole YUYV frames out (hal.md §2.3's rules, as PS3EYEDriver applies them).

    A frame starts when FID or PTS changes and ends at EOF; it is kept only when it has exactly
    `frame_bytes` and no bad payload. Every frame start gets the next index, kept or not, so a
    dropped frame leaves a gap. No I/O: `feed` takes one bulk read's bytes and its arrival time.
    """

    def __init__(self, frame_bytes: int) -> None:
        self.frame_bytes = frame_bytes
        self.index = -1               # of the frame being collected
        self.frames = 0               # kept
        self.dropped = 0              # started, but short, long or with a bad payload
        self.bad_payloads = 0
        self._fid: int | None = None
        self._pts: int | None = None
        self._collecting = False
        self._bad = False
        self._fill = 0
        self._t_first_ns = 0
        self._buf = bytearray(frame_bytes)

    def _drop(self) -> None:
        self.dropped += 1
        self._collecting = False

    def feed(self, data: bytes | bytearray | memoryview, t_ns: int) -> list[Completed]:
        out: list[Completed] = []
        view = memoryview(data)
        for start in range(0, len(view), PAYLOAD_BYTES):
            payload = view[start:start + PAYLOAD_BYTES]
            header = parse_payload_header(payload)
            if header is None:
                self.bad_payloads += 1
                self._bad = True
                continue
            if header.fid != self._fid or header.pts != self._pts:
                if self._collecting:          # the previous frame never saw its EOF
                    self._drop()
                self._fid, self._pts = header.fid, header.pts
                self.index += 1
                self._collecting, self._bad, self._fill, self._t_first_ns = True, False, 0, t_ns
            elif not self._collecting:        # more of a frame already ended or dropped
                self.bad_payloads += 1
                continue
            if header.error or header.pts is None:
                self.bad_payloads += 1
                self._bad = True
            body = payload[HEADER_BYTES:]
            end = self._fill + len(body)
            if end > self.frame_bytes:
                self._bad = True
            elif not self._bad:
                self._buf[self._fill:end] = body
            self._fill = end
            if header.eof:
                if self._bad or self._fill != self.frame_bytes:
                    self._drop()
                else:
                    out.append(Completed(self.index, self._buf, self._t_first_ns, self._pts))
                    self.frames += 1
                    self._collecting = False
                    self._buf = bytearray(self.frame_bytes)   # the kept one is handed over, not copied
        return out


def yuyv_to_bgr(data: bytes | bytearray, width: int, height: int) -> np.ndarray:
    """H×W×3 BGR uint8 of a YUYV frame (OpenCV's BT.601 video-range conversion)."""
    yuyv = np.frombuffer(data, np.uint8).reshape(height, width, 2)
    return cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV)


# -- the camera -----------------------------------------------------------------------------------


def _errno(exc: BaseException) -> int | None:
    from hal.camera.usb import usb_errno

    return usb_errno(exc)


@dataclass
class Settings:
    """What was programmed (and read back)."""

    mode: Mode
    rate: Rate
    exposure_lines: int
    gain_register: int
    wb: tuple[int, int, int] | None
    extra: dict = field(default_factory=dict)

    @property
    def exposure_us(self) -> float:
        return self.exposure_lines * self.mode.line_us(self.rate.fps)


class PS3EyeCamera(CameraBase):
    """One PS3 Eye, opened from its `usb.core.Device` (module docstring)."""

    def __init__(self, dev: Any, url: DeviceURL, clock: Clock, *, threaded: bool | None = None) -> None:
        self.device = dev
        self.url = url.text
        self.clock = clock
        mode, rate = select_mode(url)
        self.settings = Settings(mode, rate, exposure_lines(url["exposure"], mode, rate.fps, url.text),
                                 gain_register(url["gain"], url.text), parse_wb(url["wb"], url.text))
        self.size = (mode.width, mode.height)
        self.fps = float(rate.fps)
        self.simulated = url["backend"] == "sim"
        self.threaded = (not self.simulated) if threaded is None else bool(threaded)
        self.paced = not self.simulated
        self._reassembler = Reassembler(mode.frame_bytes)
        self._buffer = None
        self._ready: list[Completed] = []
        self._detached = False
        self._claimed = False
        self._closed = False
        self._streaming = False
        self._reader: Any = None          # hal.camera.usb.NewestReader, with a real camera

    # counters, also in every Frame.meta
    @property
    def frames(self) -> int:
        return self._reassembler.frames

    @property
    def dropped(self) -> int:
        return self._reassembler.dropped

    @property
    def bad_payloads(self) -> int:
        return self._reassembler.bad_payloads

    @classmethod
    def open_device(cls, dev: Any, url: DeviceURL, clock: Clock | None = None, *,
                    threaded: bool | None = None) -> PS3EyeCamera:
        cam = cls(dev, url, clock or SystemClock(), threaded=threaded)
        try:
            cam._open()
        except BaseException:
            cam.close()
            raise
        return cam

    # -- USB plumbing ------------------------------------------------------------------------------

    def _fail(self, exc: BaseException, doing: str) -> DeviceError:
        """The DeviceError (or DeviceTimeout) for a pyusb error while `doing`."""
        from hal.camera.usb import usb_failure

        return usb_failure(self.url, exc, doing, KERNEL_DRIVER)

    def bridge_write(self, reg: int, value: int) -> None:
        import usb.core

        try:
            self.device.ctrl_transfer(REQ_TYPE_OUT, REQ_REGISTER, 0, reg, bytes([value]), CTRL_TIMEOUT_MS)
        except usb.core.USBError as exc:
            raise self._fail(exc, f"writing bridge register 0x{reg:02X}") from exc

    def bridge_read(self, reg: int) -> int:
        import usb.core

        try:
            got = self.device.ctrl_transfer(REQ_TYPE_IN, REQ_REGISTER, 0, reg, 1, CTRL_TIMEOUT_MS)
        except usb.core.USBError as exc:
            raise self._fail(exc, f"reading bridge register 0x{reg:02X}") from exc
        if len(got) != 1:
            raise DeviceError(f"camera {self.url}: bridge register 0x{reg:02X} read returned {len(got)} bytes; "
                              f"replug the camera")
        return got[0]

    def _sccb_wait(self, what: str) -> None:
        status = None
        for attempt in range(SCCB_POLLS):
            status = self.bridge_read(REG_SCCB_STATUS)
            if status == SCCB_OK:
                return
            if status == SCCB_NACK:
                break
            if attempt >= 3:                  # the bus is slow (100 kHz): give it a moment
                time.sleep(0.001)
        raise DeviceError(f"camera {self.url}: the sensor did not answer {what} (SCCB status 0x{status:02X}); "
                          f"replug the camera")

    def sensor_write(self, reg: int, value: int) -> None:
        self.bridge_write(REG_SCCB_SUBADDR, reg)
        self.bridge_write(REG_SCCB_WRITE, value)
        self.bridge_write(REG_SCCB_OPERATION, OP_WRITE_3)
        self._sccb_wait(f"writing sensor register 0x{reg:02X}")

    def sensor_read(self, reg: int) -> int:
        self.bridge_write(REG_SCCB_SUBADDR, reg)
        self.bridge_write(REG_SCCB_OPERATION, OP_WRITE_2)
        self._sccb_wait(f"addressing sensor register 0x{reg:02X}")
        self.bridge_write(REG_SCCB_OPERATION, OP_READ_2)
        self._sccb_wait(f"reading sensor register 0x{reg:02X}")
        return self.bridge_read(REG_SCCB_READ)

    def _check(self, kind: str, reg: int, wrote: int, got: int) -> None:
        if got != wrote:
            name = SENSOR_NAMES.get(reg, "") if kind == "sensor" else ""
            label = f"{kind} register 0x{reg:02X}" + (f" ({name})" if name else "")
            raise DeviceError(f"camera {self.url}: {label} reads back 0x{got:02X} after writing 0x{wrote:02X}; "
                              f"replug the camera (a clone with another sensor will not take this setting)")

    def sensor_set(self, reg: int, value: int) -> None:
        """Write a sensor register and read it back (DeviceError naming it on a mismatch)."""
        self.sensor_write(reg, value)
        self._check("sensor", reg, value, self.sensor_read(reg))

    def bridge_set(self, reg: int, value: int) -> None:
        self.bridge_write(reg, value)
        self._check("bridge", reg, value, self.bridge_read(reg))

    def _led(self, on: bool) -> None:
        # gspca: bit 7 of 0x21 is the LED pin's direction, of 0x23 its level
        self.bridge_write(REG_LED_DIR, self.bridge_read(REG_LED_DIR) | LED_BIT)
        out = self.bridge_read(REG_LED_OUT)
        self.bridge_write(REG_LED_OUT, out | LED_BIT if on else out & ~LED_BIT)
        if not on:
            self.bridge_write(REG_LED_DIR, self.bridge_read(REG_LED_DIR) & ~LED_BIT)

    # -- open / configure ------------------------------------------------------------------------

    def _claim(self) -> None:
        import usb.core
        import usb.util

        dev = self.device
        try:
            if dev.is_kernel_driver_active(INTERFACE):
                dev.detach_kernel_driver(INTERFACE)   # gspca_ov534; the microphones (1, 2) stay with ALSA
                self._detached = True
        except NotImplementedError:                   # backends without the call (not Linux)
            pass
        except usb.core.USBError as exc:
            raise self._fail(exc, f"detaching its kernel driver {KERNEL_DRIVER}") from exc
        try:
            try:
                dev.get_active_configuration()
            except usb.core.USBError:
                dev.set_configuration()
            usb.util.claim_interface(dev, INTERFACE)
            self._claimed = True
        except usb.core.USBError as exc:
            raise self._fail(exc, "claiming its video interface") from exc

    def _open(self) -> None:
        import usb.util

        self._claim()
        # Reset the bridge and the sensor, identify the sensor (ov534.c sd_init).
        self.bridge_write(0xE7, 0x3A)
        self.bridge_write(REG_STREAM, BRIDGE_RESET)
        time.sleep(0.1)
        self.bridge_write(REG_SCCB_ADDRESS, SENSOR_ADDRESS)
        self.sensor_write(S_COM7, COM7_RESET)
        time.sleep(0.01)
        self.sensor_read(S_PID)                       # the first read after a reset is stale (gspca reads twice)
        pid = self.sensor_read(S_PID)
        self.sensor_read(S_VER)
        ver = self.sensor_read(S_VER)
        if pid != SENSOR_PID:
            raise DeviceError(f"camera {self.url}: sensor id 0x{pid:02X}{ver:02X} is not an OV772x, so this is "
                              f"not a PS3 Eye this driver knows; use v4l2:// with the kernel's driver")
        self.settings.extra["sensor_id"] = pid << 8 | ver
        for reg, value in BRIDGE_INIT:
            self.bridge_write(reg, value)
        self._led(True)
        for reg, value in SENSOR_INIT:
            self.sensor_write(reg, value)
        self.bridge_write(REG_STREAM, STREAM_OFF)
        self._led(False)
        self._configure()
        self._buffer = usb.util.create_buffer(READ_BYTES)
        self._led(True)
        self.bridge_write(REG_STREAM, STREAM_ON)
        self._streaming = True
        if self.threaded:
            from hal.camera.usb import NewestReader

            self._reader = NewestReader(self._next_completed, f"ps3eye {self.url}", self.url,
                                        READ_DEADLINE_S).start()

    def _configure(self) -> None:
        """Mode, frame rate, then the manual controls (ov534.c sd_start's order), each read back."""
        s = self.settings
        for reg, value in s.mode.bridge_start:
            self.bridge_write(reg, value)
        for reg in (REG_HSIZE_8, REG_VSIZE_8):
            self._check("bridge", reg, dict(s.mode.bridge_start)[reg], self.bridge_read(reg))
        for reg, value in s.mode.sensor_start:
            self.sensor_set(reg, value)
        self.sensor_set(S_CLKRC, s.rate.clkrc)
        self.sensor_set(S_COM4, s.rate.com4)
        self.bridge_set(REG_RATE, s.rate.bridge_e5)
        # Automatic controls off first, so nothing overwrites the manual values after they are set.
        self.sensor_set(S_COM8, self.sensor_read(S_COM8) & ~COM8_AUTO)
        self.sensor_set(S_COM5, self.sensor_read(S_COM5) & ~COM5_AUTO_FRAME_RATE)
        self.sensor_set(S_AWB_CTRL0, self.sensor_read(S_AWB_CTRL0) & ~AWB_CTRL0_AUTO)
        self.sensor_set(S_DSP_CTRL1, self.sensor_read(S_DSP_CTRL1) & ~DSP_CTRL1_AUTO)
        self.sensor_set(S_GAIN, s.gain_register)
        self.sensor_set(S_AECH, s.exposure_lines >> 8)
        self.sensor_set(S_AEC, s.exposure_lines & 0xFF)
        if s.wb is not None:
            r, g, b = s.wb
            self.sensor_set(S_RED, r)
            self.sensor_set(S_GREEN, g)
            self.sensor_set(S_BLUE, b)
        s.extra["wb"] = (self.sensor_read(S_RED), self.sensor_read(S_GREEN), self.sensor_read(S_BLUE))

    # -- streaming ----------------------------------------------------------------------------------

    def _bulk_read(self) -> int:
        """One bulk read into the buffer; a stall is cleared and retried once."""
        import usb.core

        for attempt in (0, 1):
            try:
                return self.device.read(ENDPOINT, self._buffer, READ_TIMEOUT_MS)
            except usb.core.USBError as exc:
                if _errno(exc) == errno.EPIPE and attempt == 0:
                    logger.warning("%s: endpoint 0x%02X stalled; clearing the halt and retrying", self.url, ENDPOINT)
                    try:
                        self.device.clear_halt(ENDPOINT)
                    except usb.core.USBError as exc2:
                        raise self._fail(exc2, "clearing a stalled endpoint") from exc2
                    continue
                if _errno(exc) == errno.EPIPE:
                    raise DeviceError(f"camera {self.url}: endpoint 0x{ENDPOINT:02X} stalls again after clearing "
                                      f"the halt; replug the camera") from exc
                raise self._fail(exc, "reading frames") from exc
        raise AssertionError("unreachable")

    def _next_completed(self) -> Completed:
        """Bulk reads until a whole frame is reassembled (the read loop: it only moves data)."""
        deadline = time.monotonic() + READ_DEADLINE_S
        while not self._ready:
            if self._closed:
                raise DeviceError(f"camera {self.url}: camera is closed")
            n = self._bulk_read()
            self._ready.extend(self._reassembler.feed(memoryview(self._buffer)[:n], self.clock.now_ns()))
            if not self._ready and time.monotonic() > deadline:
                raise DeviceTimeout(f"camera {self.url}: no whole frame in {READ_DEADLINE_S:g} s "
                                    f"({self.dropped} dropped, {self.bad_payloads} bad payloads); replug the camera "
                                    f"or use a USB port of its own")
        return self._ready.pop(0)

    def read(self) -> Frame:
        if self._closed:
            raise DeviceError(f"camera {self.url}: camera is closed")
        done = self._reader.take() if self._reader is not None else self._next_completed()
        s = self.settings
        image = yuyv_to_bgr(done.data, s.mode.width, s.mode.height)
        return Frame(image=image, seq=done.index, t_capture_ns=done.t_first_ns,
                     meta={"pts": done.pts, "frames": self.frames, "dropped": self.dropped,
                           "bad_payloads": self.bad_payloads, "mode": s.mode.name, "fps": s.rate.fps,
                           "exposure_us": s.exposure_us, "gain": s.gain_register, "wb": s.extra.get("wb")})

    def close(self) -> None:
        import usb.core
        import usb.util

        if self._closed:
            return
        self._closed = True
        if self._reader is not None:
            self._reader.close(2 * READ_TIMEOUT_MS / 1000)
        steps = []
        if self._streaming:
            steps += [lambda: self.bridge_write(REG_STREAM, STREAM_OFF), lambda: self._led(False)]
        if self._claimed:
            steps.append(lambda: usb.util.release_interface(self.device, INTERFACE))
        if self._detached:
            steps.append(lambda: self.device.attach_kernel_driver(INTERFACE))   # give it back to gspca_ov534
        steps.append(lambda: usb.util.dispose_resources(self.device))
        for step in steps:
            try:
                step()
            except (usb.core.USBError, DeviceError, NotImplementedError) as exc:
                # an unplugged camera cannot be stopped or handed back; nothing is left to free
                logger.debug("%s: closing: %s", self.url, exc)


READ_TIMEOUT_MS = 1000        # one bulk read; the longest gap in a stream is a 15 fps frame's blanking
READ_DEADLINE_S = 3.0         # read() gives up when no whole frame arrives in this long


# -- benchmark ------------------------------------------------------------------------------------


def bench(frames: int = 200) -> dict:
    """The driver's cost per frame at 320×240 on pre-made payloads (no rendering): ``core`` is
    payload walking + reassembly + YUYV→BGR + the Frame hand-over on pre-made 16 KiB reads;
    ``pyusb`` is `read()` through pyusb and the simulated device serving pre-encoded frames (adds
    pyusb's per-read cost and the fake backend's copies). Returns the medians (ms) and what they
    leave of the 187 fps frame period."""
    from hal.camera.ps3eye_sim import SimPS3Eye, bgr_to_yuyv, packetize
    from hal.camera.usb import UsbCamera
    from hal.url import parse

    mode = MODES["320x240"]
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (mode.height, mode.width, 3), dtype=np.uint8) for _ in range(2)]
    yuyv = [bgr_to_yuyv(img) for img in images]
    reads: list[list[bytes]] = []
    for i in range(2):                       # two frames, FID 0 and 1, cycled
        stream = b"".join(packetize(yuyv[i], fid=i, pts=1000 * (i + 1)))
        reads.append([stream[o:o + READ_BYTES] for o in range(0, len(stream), READ_BYTES)])
    clock = SystemClock()
    reasm = Reassembler(mode.frame_bytes)
    buf = bytearray(READ_BYTES)
    core_ms = []
    for k in range(frames):
        t0 = time.perf_counter()
        got: list[Completed] = []
        for chunk in reads[k % 2]:
            n = len(chunk)
            buf[:n] = chunk                  # what libusb does into pyusb's buffer
            got += reasm.feed(memoryview(buf)[:n], clock.now_ns())
        done = got[0]
        Frame(image=yuyv_to_bgr(done.data, mode.width, mode.height), seq=done.index, t_capture_ns=done.t_first_ns,
              meta={"pts": done.pts, "frames": reasm.frames})
        core_ms.append((time.perf_counter() - t0) * 1e3)

    url = parse("usb://1415:2000?backend=sim&mode=320x240", {"usb": UsbCamera.SCHEME}, kind="camera")
    import usb.core

    from hal.usbfake import FakeBackend

    sim = SimPS3Eye(yuyv_frames=yuyv)
    dev = usb.core.find(idVendor=0x1415, idProduct=0x2000, backend=FakeBackend([sim]))
    cam = PS3EyeCamera.open_device(dev, url, clock)
    usb_ms = []
    try:
        cam.read()
        for _ in range(frames):
            t0 = time.perf_counter()
            cam.read()
            usb_ms.append((time.perf_counter() - t0) * 1e3)
    finally:
        cam.close()
    core, viausb = float(np.median(core_ms)), float(np.median(usb_ms))
    result = {"frames": frames, "core_ms": core, "core_fps": 1e3 / core, "pyusb_ms": viausb,
              "pyusb_fps": 1e3 / viausb, "camera_fps": 187.0,
              "core_share_of_187fps_period": core / (1e3 / 187), "pyusb_share_of_187fps_period": viausb / (1e3 / 187)}
    return result


