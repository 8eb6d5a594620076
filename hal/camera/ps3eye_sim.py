# SPDX-License-Identifier: MIT
"""A simulated PS3 Eye behind `hal.usbfake`: ``usb://1415:2000?backend=sim&camera=0&motion=walk``.

It speaks the protocol `hal.camera.ps3eye` drives, byte for byte: the OV534 bridge's register
file (vendor request 0x01, 0x40 write / 0xC0 read, wIndex = register; the auto-incrementing
indirect format registers 0x1C/0x1D), its SCCB master (sub-address 0xF2, data 0xF3, operation
0xF5, result 0xF4, status 0xF6, which answers "busy" once per operation so the driver's polling
is exercised) and the OV7725's register file behind it (reset by COM7 bit 7, id 0x7721). Writing
0x00 to bridge 0xE0 starts the stream: each frame of the simulator (`hal.camera.simulated`,
``rate=max``: rendered on demand when the driver reads, never paced) is resized to the frame size
the bridge was given (0xC0/0xC1 × 8), scaled by the programmed gain, exposure and white balance
relative to the driver's defaults (so the defaults serve the simulator's image unchanged),
converted to YUYV (BT.601 video range, as OpenCV decodes it) and served from bulk endpoint 0x81
as payloads of the programmed size (2048 bytes) with 12-byte headers (EOH|SCR|PTS, FID toggling
per frame, EOF on the last; PTS and SCR in µs of the simulator's frame instant), packed into the
bulk reads with a short payload ending a transfer, as the bridge does.

The simulator runs at the URL's ``fps`` (default the mode's highest), so frame ``seq`` shows the
scene at ``seq / fps``; the rate the registers program is `programmed_fps`.

Faults a test sets (besides `FakeDevice`'s ``unplugged``, ``stalled``, ``kernel_driver``):
``lose_payload`` (frame numbers whose middle payload never arrives), ``error_payload`` (frame
numbers with one payload flagged ERR), ``unplug_at`` (a frame number halfway through which the
camera goes away), ``stall_at`` (a frame number before which the endpoint stalls once),
``stall_always`` (the endpoint stalls on every read, even after a clear), ``frozen`` (streaming
but no data: reads time out).
"""

from __future__ import annotations

import errno
import time
from collections import deque
from typing import Any

import cv2
import numpy as np

from hal.camera.ps3eye import (
    BRIDGE_RESET,
    DEFAULT_EXPOSURE_LINES,
    DEFAULT_GAIN,
    EOF,
    EOH,
    ERR,
    FID,
    HEADER_BYTES,
    MODES,
    OP_READ_2,
    OP_WRITE_2,
    OP_WRITE_3,
    PAYLOAD_BYTES,
    PTS,
    REG_HSIZE_8,
    REG_INDIRECT_ADDR,
    REG_INDIRECT_DATA,
    REG_SCCB_ADDRESS,
    REG_SCCB_OPERATION,
    REG_SCCB_READ,
    REG_SCCB_STATUS,
    REG_SCCB_SUBADDR,
    REG_SCCB_WRITE,
    REG_STREAM,
    REG_VSIZE_8,
    REQ_REGISTER,
    REQ_TYPE_IN,
    REQ_TYPE_OUT,
    S_AEC,
    S_AECH,
    S_BLUE,
    S_COM7,
    S_GAIN,
    S_GREEN,
    S_RED,
    SCCB_BUSY,
    SCCB_NACK,
    SCCB_OK,
    SCR,
    SENSOR_ADDRESS,
    STREAM_ON,
    gain_factor,
    gain_register,
    select_mode,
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

__all__ = ["SENSOR_RESET", "SimPS3Eye", "bgr_to_yuyv", "packetize"]

# OV7725 power-on values of the registers the simulation reads (the rest reset to 0).
SENSOR_RESET = {0x0A: 0x77, 0x0B: 0x21, 0x1C: 0x7F, 0x1D: 0xA2, S_BLUE: 0x80, S_RED: 0x80, S_GREEN: 0x80,
                0x0C: 0x10, 0x0D: 0x41, 0x0E: 0x01, 0x11: 0x80, 0x13: 0x8F, 0x63: 0xE0, 0x64: 0xFF}
WB_UNITY = 0x80               # the simulation's 1× channel gain (the reset value)


def bgr_to_yuyv(image: np.ndarray) -> bytes:
    """YUYV bytes of an H×W×3 BGR uint8 image (W even): BT.601 video range, the inverse of
    OpenCV's COLOR_YUV2BGR_YUYV, chroma averaged over each horizontal pixel pair."""
    bgr = image.astype(np.float32)
    b, g, r = bgr[..., 0], bgr[..., 1], bgr[..., 2]
    y = 16 + 0.256788 * r + 0.504129 * g + 0.097906 * b
    u = 128 - 0.148223 * r - 0.290993 * g + 0.439216 * b
    v = 128 + 0.439216 * r - 0.367788 * g - 0.071427 * b
    u2 = (u[:, 0::2] + u[:, 1::2]) / 2
    v2 = (v[:, 0::2] + v[:, 1::2]) / 2
    h, w = y.shape
    out = np.empty((h, w, 2), np.float32)
    out[..., 0] = y
    out[:, 0::2, 1] = u2
    out[:, 1::2, 1] = v2
    return np.clip(np.rint(out), 0, 255).astype(np.uint8).tobytes()


def packetize(data: bytes, *, fid: int, pts: int, payload_bytes: int = PAYLOAD_BYTES, lose: bool = False,
              error: bool = False) -> list[bytes]:
    """One frame's payloads: `payload_bytes` each (the last shorter) with the bridge's 12-byte
    header. `lose` leaves out the middle payload, `error` flags it ERR."""
    body = payload_bytes - HEADER_BYTES
    chunks = [data[o:o + body] for o in range(0, len(data), body)]
    out = []
    middle = len(chunks) // 2
    for i, chunk in enumerate(chunks):
        if lose and i == middle:
            continue
        info = EOH | SCR | PTS | (fid & FID) | (EOF if i == len(chunks) - 1 else 0) | (ERR if error and i == middle
                                                                                          else 0)
        scr = (pts & 0xFFFFFFFF).to_bytes(4, "little") + ((pts // 1000) & 0x7FF).to_bytes(2, "little")
        out.append(bytes([HEADER_BYTES, info]) + (pts & 0xFFFFFFFF).to_bytes(4, "little") + scr + chunk)
    return out


class SimPS3Eye(FakeDevice):
    """A PS3 Eye on a simulated bus (module docstring)."""

    descriptor = DeviceDesc(0x1415, 0x2000, bcdDevice=0x0100)
    configuration = ConfigDesc([
        InterfaceDesc(0, 0xFF, 0x00, endpoints=[EndpointDesc(0x81, 0x02, 512)]),           # video, vendor class
        InterfaceDesc(1, 0x01, 0x01),                                                      # audio control
        InterfaceDesc(2, 0x01, 0x02, endpoints=[EndpointDesc(0x82, 0x05, 0), ]),           # microphones
    ])

    def __init__(self, source: Any = None, *, fps: float = 187.0, yuyv_frames: list[bytes] | None = None) -> None:
        super().__init__()
        self.strings = {1: "OmniVision Technologies, Inc.", 2: "USB Camera-B4.09.24.1", 3: "SIMPS3EYE0"}
        self.kernel_driver = {0, 1, 2}          # gspca_ov534 holds the video, snd-usb-audio the microphones
        self.source = source                    # a SimCamera (render(seq) -> Frame), or None with yuyv_frames
        self.fps = float(fps)
        self.yuyv_frames = yuyv_frames
        self.bridge = bytearray(256)
        self.indirect = bytearray(256)
        self._indirect_addr = 0
        self.sensor = bytearray(256)
        self._sensor_reset()
        self._sccb_pointer = 0
        self._sccb_status = SCCB_OK
        self._busy_once = False
        self.sccb_ops = 0
        self.streaming = False
        self.seq = 0                            # the next frame to serve
        self.served = 0
        self._queue: deque = deque()
        # faults
        self.lose_payload: set[int] = set()
        self.error_payload: set[int] = set()
        self.unplug_at: int | None = None
        self.stall_at: int | None = None
        self.stall_always = False
        self.frozen = False

    @classmethod
    def from_url(cls, url) -> SimPS3Eye:
        from hal.camera.usb import sim_source

        _, rate = select_mode(url)
        return cls(sim_source(url, fps=rate.fps), fps=rate.fps)

    # -- registers ------------------------------------------------------------------------------------

    def _sensor_reset(self) -> None:
        self.sensor[:] = bytes(256)
        for reg, value in SENSOR_RESET.items():
            self.sensor[reg] = value

    def _sensor_write(self, reg: int, value: int) -> None:
        if reg in (0x0A, 0x0B, 0x1C, 0x1D):     # ids are read-only
            return
        if reg == S_COM7 and value & 0x80:      # SCCB reset: every register to its default, bit self-clears
            self._sensor_reset()
            return
        self.sensor[reg] = value

    def control_out(self, request_type: int, request: int, value: int, index: int, data: bytes) -> int:
        if request_type != REQ_TYPE_OUT or request != REQ_REGISTER or len(data) != 1 or index > 0xFF:
            raise usb_error(errno.EPIPE, "Pipe error")
        reg, val = index, data[0]
        if reg == REG_INDIRECT_ADDR:
            self._indirect_addr = val
        elif reg == REG_INDIRECT_DATA:            # auto-increments, as the bridge tables assume
            self.indirect[self._indirect_addr] = val
            self._indirect_addr = (self._indirect_addr + 1) & 0xFF
        elif reg == REG_SCCB_OPERATION:
            self._sccb(val)
        elif reg == REG_STREAM:
            self._stream(val)
        self.bridge[reg] = val
        return 1

    def control_in(self, request_type: int, request: int, value: int, index: int, length: int) -> bytes:
        if request_type != REQ_TYPE_IN or request != REQ_REGISTER or length < 1 or index > 0xFF:
            raise usb_error(errno.EPIPE, "Pipe error")
        if index == REG_SCCB_STATUS:
            if self._busy_once:                  # the bus takes a moment: one "busy" per operation
                self._busy_once = False
                return bytes([SCCB_BUSY])
            return bytes([self._sccb_status])
        return bytes([self.bridge[index]])

    def _sccb(self, op: int) -> None:
        self.sccb_ops += 1
        self._busy_once = True
        if self.bridge[REG_SCCB_ADDRESS] != SENSOR_ADDRESS:
            self._sccb_status = SCCB_NACK        # nobody at that address
            return
        self._sccb_status = SCCB_OK
        if op == OP_WRITE_3:
            self._sensor_write(self.bridge[REG_SCCB_SUBADDR], self.bridge[REG_SCCB_WRITE])
        elif op == OP_WRITE_2:
            self._sccb_pointer = self.bridge[REG_SCCB_SUBADDR]
        elif op == OP_READ_2:
            self.bridge[REG_SCCB_READ] = self.sensor[self._sccb_pointer]
        else:
            self._sccb_status = SCCB_NACK

    def _stream(self, value: int) -> None:
        if value == STREAM_ON and not self.streaming:
            self.streaming = True
            self._queue.clear()
        elif value != STREAM_ON:
            self.streaming = False
            self._queue.clear()
        if value == BRIDGE_RESET:
            self.indirect[:] = bytes(256)

    # -- what the registers say ------------------------------------------------------------------

    @property
    def frame_size(self) -> tuple[int, int]:
        return self.bridge[REG_HSIZE_8] * 8, self.bridge[REG_VSIZE_8] * 8

    @property
    def payload_bytes(self) -> int:
        return (self.indirect[1] << 8 | self.indirect[2]) * 4

    @property
    def frame_bytes_programmed(self) -> int:
        return (self.indirect[3] << 16 | self.indirect[4] << 8 | self.indirect[5]) * 4

    @property
    def exposure_lines(self) -> int:
        return self.sensor[S_AECH] << 8 | self.sensor[S_AEC]

    @property
    def gain(self) -> int:
        return self.sensor[S_GAIN]

    @property
    def wb(self) -> tuple[int, int, int]:
        return self.sensor[S_RED], self.sensor[S_GREEN], self.sensor[S_BLUE]

    @property
    def programmed_fps(self) -> float | None:
        """The table rate the sensor's CLKRC/COM4 and the bridge's 0xE5 select, or None."""
        name = f"{self.frame_size[0]}x{self.frame_size[1]}"
        for rate in MODES[name].rates if name in MODES else ():
            if (rate.clkrc, rate.com4, rate.bridge_e5) == (self.sensor[0x11], self.sensor[0x0D], self.bridge[0xE5]):
                return rate.fps
        return None

    # -- frames -------------------------------------------------------------------------------------

    def image(self, seq: int) -> np.ndarray:
        """Frame `seq` as the sensor outputs it: the simulator's, resized and exposed as programmed."""
        w, h = self.frame_size
        img = self.source.render(seq).image
        if img.shape[1] != w or img.shape[0] != h:
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        scale = (gain_factor(self.gain) / gain_factor(gain_register(DEFAULT_GAIN))
                 * self.exposure_lines / DEFAULT_EXPOSURE_LINES)
        r, g, b = self.wb
        per_channel = np.array([b, g, r], np.float32) / WB_UNITY * scale
        if not np.allclose(per_channel, 1.0):
            img = np.clip(img.astype(np.float32) * per_channel, 0, 255).astype(np.uint8)
        return img

    def _frame_payloads(self, seq: int) -> list:
        if self.yuyv_frames is not None:
            data = self.yuyv_frames[seq % len(self.yuyv_frames)]
        else:
            data = bgr_to_yuyv(self.image(seq))
        pts_us = round(seq * 1e6 / self.fps)
        items: list = packetize(data, fid=seq & 1, pts=pts_us, payload_bytes=self.payload_bytes or PAYLOAD_BYTES,
                                lose=seq in self.lose_payload, error=seq in self.error_payload)
        if self.unplug_at == seq:
            items.insert(len(items) // 2, "unplug")
        if self.stall_at == seq:
            items.insert(0, "stall")
        return items

    def bulk_in(self, endpoint: int, length: int, timeout_ms: int) -> bytes:
        if endpoint != 0x81:
            raise usb_error(errno.EPIPE, "Pipe error")
        if self.stall_always:
            raise usb_error(errno.EPIPE, "Pipe error")
        if not self.streaming or self.frozen:
            time.sleep(min(timeout_ms, 20) / 1000)
            raise timeout_error()
        out = bytearray()
        while len(out) < length:
            if not self._queue:
                if out:                           # a transfer ends at the end of a frame anyway
                    break
                self._queue.extend(self._frame_payloads(self.seq))
                self.seq += 1
                self.served += 1
            item = self._queue[0]
            if item == "unplug":
                self._queue.popleft()
                if out:
                    self._queue.appendleft(item)   # deliver what came before, go away on the next read
                    break
                self.unplugged = True
                raise usb_error(errno.ENODEV, "No such device (it may have been disconnected)")
            if item == "stall":
                self._queue.popleft()
                if out:
                    self._queue.appendleft(item)
                    break
                self.stalled.add(endpoint)
                raise usb_error(errno.EPIPE, "Pipe error")
            room = length - len(out)
            if len(item) > room:                  # a payload split across transfers
                out += item[:room]
                self._queue[0] = item[room:]
                break
            out += self._queue.popleft()
            if len(item) < (self.payload_bytes or PAYLOAD_BYTES):
                break                             # a short packet ends the bulk transfer
        return bytes(out)
