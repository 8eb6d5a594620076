# SPDX-License-Identifier: MIT
"""A simulated USB3 Vision camera behind `hal.usbfake`: ``usb://1209:0001?backend=sim``.

It answers the driver (`hal.camera.u3v`) byte for byte: the U3V interfaces and device-info
descriptor; U3VCP READMEM/WRITEMEM on the control endpoints; a register space with the ABRM (at 0),
SBRM, SIRM, a manifest and the feature registers a small GenICam XML (`XML`, plain or zipped)
describes; and, while the SIRM stream is enabled and AcquisitionStart was executed, blocks on the
stream endpoint: a leader, the payload in the transfer sizes the host wrote to the SIRM, a trailer.

The image: each frame of ``sim://?camera=..&motion=..&rate=max`` (640×480 BGR) scaled to cover the
1280×1024 sensor and centre-cropped (`sensor_image`), cut to the region (OffsetX/Y, Width, Height)
and converted to the PixelFormat (a Bayer format is the mosaic of the BGR image, `mosaic`). The
BGR region sent in block N is kept in ``sent[N]`` (the last few) for tests. Exposure and gain are
stored, not applied to the pixels. Timestamps: a device clock counting ticks of ABRM
``TimestampIncrement`` ns (1 by default: 1 GHz) since the device "booted", far from the host's
clock; block N is stamped when it is captured, and its host instant kept in ``captured_host_ns[N]``.

Faults a test sets on the instance:
``drop_payload`` (block ids whose first payload transfer is lost), ``unplug_at_block`` (the device
vanishes after that block's leader), ``stall_at_block`` (the stream endpoint halts after that
block's leader, the block is lost), ``stalled`` (FakeDevice: endpoint addresses that stall until
cleared), ``refuse`` (register address -> status for every write there), ``pending`` (the next N
commands answer PENDING_ACK first, their real ack ``pending_delay_ms`` later), ``silent`` (the next N
commands get no answer). ``request_ids`` logs every command's id.
"""

from __future__ import annotations

import errno
import io
import struct
import threading
import time
import zipfile
from collections import OrderedDict, deque
from typing import Any

import cv2
import numpy as np

from hal.camera.u3v import (
    ABRM_CAPABILITY,
    ABRM_DEVICE_VERSION,
    ABRM_FAMILY,
    ABRM_GENCP_VERSION,
    ABRM_MANIFEST_TABLE,
    ABRM_MANUFACTURER,
    ABRM_MANUFACTURER_INFO,
    ABRM_MAX_RESPONSE_MS,
    ABRM_MODEL,
    ABRM_SBRM,
    ABRM_SERIAL,
    ABRM_SIZE,
    ABRM_TIMESTAMP,
    ABRM_TIMESTAMP_INCREMENT,
    ABRM_TIMESTAMP_LATCH,
    ABRM_USER_NAME,
    FLAG_REQUEST_ACK,
    LEADER,
    PIXEL_FORMATS,
    SBRM_MAX_ACK,
    SBRM_MAX_CMD,
    SBRM_NUM_STREAMS,
    SBRM_SIRM,
    SBRM_SIZE,
    SBRM_U3V_VERSION,
    SCHEMA_XML,
    SCHEMA_ZIP,
    SIRM_CONTROL,
    SIRM_FINAL1,
    SIRM_FINAL2,
    SIRM_INFO,
    SIRM_MAX_LEADER,
    SIRM_MAX_TRAILER,
    SIRM_PAYLOAD_COUNT,
    SIRM_PAYLOAD_SIZE,
    SIRM_REQ_LEADER,
    SIRM_REQ_PAYLOAD,
    SIRM_REQ_TRAILER,
    SIRM_SIZE,
    TRAILER,
    Cmd,
    DeviceInfo,
    Leader,
    ManifestEntry,
    Status,
    Trailer,
    decode_packet,
    encode_device_info,
    encode_leader,
    encode_manifest_entry,
    encode_packet,
    encode_trailer,
    parse_readmem,
    parse_writemem,
    pending_ack_scd,
    writemem_ack_scd,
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

__all__ = ["SENSOR", "XML", "SimU3V", "encode_pixels", "mosaic", "sensor_image"]

SENSOR = (1280, 1024)
EP_CTRL_OUT, EP_CTRL_IN, EP_EVENT, EP_STREAM = 0x01, 0x81, 0x82, 0x83
SBRM_ADDR, SIRM_ADDR, MANIFEST_ADDR, FEATURES_ADDR, XML_ADDR = 0x1000, 0x2000, 0x3000, 0x10000, 0x100000
MAX_CMD_BYTES = MAX_ACK_BYTES = 1024 + 12   # small, so the XML read is cut into many commands
RESPONSE_MS = 50

# feature register offsets from FEATURES_ADDR (u32 little-endian unless noted)
F = {"Width": 0x00, "Height": 0x04, "OffsetX": 0x08, "OffsetY": 0x0C, "WidthMax": 0x10, "HeightMax": 0x14,
     "PixelFormat": 0x18, "PayloadSize": 0x1C, "ExposureTime": 0x20, "GainRaw": 0x28, "ExposureAuto": 0x2C,
     "GainAuto": 0x30, "AcquisitionFrameRateEnable": 0x34, "AcquisitionFrameRate": 0x38, "TriggerMode": 0x40,
     "TriggerSource": 0x44, "TriggerSelector": 0x48, "TriggerSoftware": 0x4C, "AcquisitionMode": 0x50,
     "AcquisitionStart": 0x54, "AcquisitionStop": 0x58}
FEATURES_SIZE = 0x60
READ_ONLY = {"WidthMax", "HeightMax", "PayloadSize"}
FLOATS = {"ExposureTime", "AcquisitionFrameRate"}        # 8-byte IEEE doubles


def _int_reg(name: str, access: str = "RW") -> str:
    return (f'  <IntReg Name="{name}Reg">\n    <Address>0x{FEATURES_ADDR + F[name]:x}</Address>\n'
            f'    <Length>4</Length>\n    <AccessMode>{access}</AccessMode>\n    <pPort>Device</pPort>\n'
            f'    <Sign>Unsigned</Sign>\n    <Endianess>LittleEndian</Endianess>\n  </IntReg>\n')


def _float_reg(name: str) -> str:
    return (f'  <FloatReg Name="{name}Reg">\n    <Address>0x{FEATURES_ADDR + F[name]:x}</Address>\n'
            f'    <Length>8</Length>\n    <AccessMode>RW</AccessMode>\n    <pPort>Device</pPort>\n'
            f'    <Endianess>LittleEndian</Endianess>\n  </FloatReg>\n')


def _enum(name: str, entries: dict[str, int]) -> str:
    body = "".join(f'    <EnumEntry Name="{k}"><Value>{v}</Value></EnumEntry>\n' for k, v in entries.items())
    return f'  <Enumeration Name="{name}" NameSpace="Standard">\n{body}    <pValue>{name}Reg</pValue>\n  </Enumeration>\n'


def _command(name: str) -> str:
    return (f'  <Command Name="{name}" NameSpace="Standard">\n    <pValue>{name}Reg</pValue>\n'
            f'    <CommandValue>1</CommandValue>\n  </Command>\n')


def _category(name: str, features: tuple[str, ...]) -> str:
    body = "".join(f"    <pFeature>{f}</pFeature>\n" for f in features)
    return f'  <Category Name="{name}" NameSpace="Standard">\n{body}  </Category>\n'


def _integer(name: str, lo: int | None = None, pmax: str | None = None, inc: int | None = None) -> str:
    limits = (f"    <Min>{lo}</Min>\n" if lo is not None else "") + (f"    <pMax>{pmax}</pMax>\n" if pmax else "") \
        + (f"    <Inc>{inc}</Inc>\n" if inc else "")
    return f'  <Integer Name="{name}" NameSpace="Standard">\n    <pValue>{name}Reg</pValue>\n{limits}  </Integer>\n'


def _float(name: str, pvalue: str, lo: float, hi: float, unit: str) -> str:
    return (f'  <Float Name="{name}" NameSpace="Standard">\n    <pValue>{pvalue}</pValue>\n    <Min>{lo}</Min>\n'
            f"    <Max>{hi}</Max>\n    <Unit>{unit}</Unit>\n  </Float>\n")


_HEADER = (
    '<?xml version="1.0" encoding="utf-8"?>\n'
    '<RegisterDescription ModelName="SimU3V" VendorName="blobcap" ToolTip="blobcap simulated USB3 Vision camera"'
    ' StandardNameSpace="None" SchemaMajorVersion="1" SchemaMinorVersion="1" SchemaSubMinorVersion="0"'
    ' MajorVersion="1" MinorVersion="0" SubMinorVersion="0" ProductGuid="6f1c4a52-0d55-4b5e-9a43-1209000100ff"'
    ' VersionGuid="6f1c4a52-0d55-4b5e-9a43-1209000100a1" xmlns="http://www.genicam.org/GenApi/Version_1_1"'
    ' xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="http://www.genicam.org/GenApi/'
    'Version_1_1 http://www.genicam.org/GenApi/GenApiSchema_Version_1_1.xsd">\n'
)
_GAIN_CONVERTER = (
    '  <Converter Name="GainConverter">\n    <FormulaTo>FROM * 10</FormulaTo>\n'
    "    <FormulaFrom>TO / 10</FormulaFrom>\n    <pValue>GainRawReg</pValue>\n    <Slope>Increasing</Slope>\n"
    "  </Converter>\n"
)
_FRAME_RATE_ENABLE = (
    '  <Boolean Name="AcquisitionFrameRateEnable" NameSpace="Standard">\n'
    "    <pValue>AcquisitionFrameRateEnableReg</pValue>\n    <OnValue>1</OnValue>\n    <OffValue>0</OffValue>\n"
    "  </Boolean>\n"
)


def _build_xml() -> str:
    """The camera's GenICam file: categories, features, the registers behind them (GenApi 1.1)."""
    pf = {v[0]: v[1] for v in PIXEL_FORMATS.values()}
    commands = ("TriggerSoftware", "AcquisitionStart", "AcquisitionStop")
    parts = [
        _HEADER,
        _category("Root", ("ImageFormatControl", "AcquisitionControl", "AnalogControl")),
        _category("ImageFormatControl", ("Width", "Height", "OffsetX", "OffsetY", "WidthMax", "HeightMax",
                                         "PixelFormat", "PayloadSize")),
        _category("AcquisitionControl", ("AcquisitionMode", "AcquisitionStart", "AcquisitionStop",
                                         "AcquisitionFrameRateEnable", "AcquisitionFrameRate", "ExposureAuto",
                                         "ExposureTime", "TriggerSelector", "TriggerMode", "TriggerSource",
                                         "TriggerSoftware")),
        _category("AnalogControl", ("GainAuto", "Gain")),
        _integer("Width", 16, "WidthMax", 8), _integer("Height", 2, "HeightMax", 2),
        _integer("OffsetX", 0, "WidthMax", 2), _integer("OffsetY", 0, "HeightMax", 2),
        _integer("WidthMax"), _integer("HeightMax"), _integer("PayloadSize"),
        _enum("PixelFormat", pf),
        _float("ExposureTime", "ExposureTimeReg", 10, 1000000, "us"),
        _float("Gain", "GainConverter", 0, 24, "dB"), _GAIN_CONVERTER,
        _enum("ExposureAuto", {"Off": 0, "Continuous": 2}), _enum("GainAuto", {"Off": 0, "Continuous": 2}),
        _FRAME_RATE_ENABLE, _float("AcquisitionFrameRate", "AcquisitionFrameRateReg", 1, 200, "Hz"),
        _enum("TriggerSelector", {"FrameStart": 0}), _enum("TriggerMode", {"Off": 0, "On": 1}),
        _enum("TriggerSource", {"Line0": 0, "Software": 7}),
        _enum("AcquisitionMode", {"Continuous": 0, "SingleFrame": 1}),
        *(_command(c) for c in commands),
    ]
    for name in F:
        if name in FLOATS:
            parts.append(_float_reg(name))
        else:
            parts.append(_int_reg(name, "RO" if name in READ_ONLY else ("WO" if name in commands else "RW")))
    parts.append('  <Port Name="Device" NameSpace="Standard"/>\n</RegisterDescription>\n')
    return "".join(parts)


XML = _build_xml()


# -- images (pure) -----------------------------------------------------------------------------------

def sensor_image(bgr: np.ndarray, sensor: tuple[int, int] = SENSOR) -> np.ndarray:
    """The simulator's frame scaled to cover the sensor and centre-cropped to it."""
    w, h = sensor
    scale = max(w / bgr.shape[1], h / bgr.shape[0])
    sw, sh = max(w, round(bgr.shape[1] * scale)), max(h, round(bgr.shape[0] * scale))
    big = cv2.resize(bgr, (sw, sh), interpolation=cv2.INTER_LINEAR)
    x0, y0 = (sw - w) // 2, (sh - h) // 2
    return big[y0:y0 + h, x0:x0 + w]


_CHANNEL = {"B": 0, "G": 1, "R": 2}


def mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """The H×W Bayer mosaic of a BGR image; `pattern` the 2×2 tile from the top-left: RGGB, GRBG..."""
    out = np.empty(bgr.shape[:2], np.uint8)
    for i, letter in enumerate(pattern):
        dy, dx = divmod(i, 2)
        out[dy::2, dx::2] = bgr[dy::2, dx::2, _CHANNEL[letter]]
    return out


def encode_pixels(bgr: np.ndarray, pfnc_name: str) -> bytes:
    """A BGR region as the payload bytes of a PFNC pixel format."""
    if pfnc_name == "Mono8":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).tobytes()
    if pfnc_name.startswith("Bayer"):
        # PFNC names the first row's two pixels: BayerRG8 is the tile R G / G B
        pattern = {"RG": "RGGB", "BG": "BGGR", "GR": "GRBG", "GB": "GBRG"}[pfnc_name[5:7]]
        return mosaic(bgr, pattern).tobytes()
    if pfnc_name == "RGB8":
        return np.ascontiguousarray(bgr[:, :, ::-1]).tobytes()
    if pfnc_name == "BGR8":
        return np.ascontiguousarray(bgr).tobytes()
    raise ValueError(pfnc_name)


_BPP = {v[0]: v[2] for v in PIXEL_FORMATS.values()}
_NAME = {v[1]: v[0] for v in PIXEL_FORMATS.values()}


def _text(s: str, n: int = 64) -> bytes:
    return s.encode()[:n - 1].ljust(n, b"\0")


class SimU3V(FakeDevice):
    """The simulated camera (module docstring)."""

    def __init__(self, source: Any, *, serial: str = "SIMU3V0001", zipped: bool = True, tick_ns: int = 1,
                 premade: bool = False, default_format: str = "BayerRG8") -> None:
        super().__init__()
        self.source = source
        self.premade = premade
        self.descriptor = DeviceDesc(0x1209, 0x0001, bcdUSB=0x0300, bDeviceClass=0xEF, bDeviceSubClass=0x02,
                                     bDeviceProtocol=0x01, bMaxPacketSize0=9, speed=4)
        info = DeviceInfo(gencp_version=0x00010000, u3v_version=0x00010000, guid_index=4, vendor_index=1,
                          model_index=2, family_index=5, device_version_index=6, manufacturer_info_index=7,
                          serial_index=3, user_name_index=8, speed_support=0x0C)
        bulk = {"bmAttributes": 0x02, "wMaxPacketSize": 1024}
        self.configuration = ConfigDesc([
            InterfaceDesc(0, 0xEF, 0x05, 0x00, endpoints=[EndpointDesc(EP_CTRL_OUT, **bulk),
                                                          EndpointDesc(EP_CTRL_IN, **bulk)],
                          extra_descriptors=list(encode_device_info(info))),
            InterfaceDesc(1, 0xEF, 0x05, 0x01, endpoints=[EndpointDesc(EP_EVENT, bmAttributes=0x03, wMaxPacketSize=1024,
                                                                       bInterval=9)]),
            InterfaceDesc(2, 0xEF, 0x05, 0x02, endpoints=[EndpointDesc(EP_STREAM, **bulk)]),
        ])
        self.strings.update({1: "blobcap", 2: "SimU3V", 3: serial, 4: "BLOBCAPSIMU3V0001", 5: "blobcap sim",
                             6: "1.0", 7: "simulated", 8: ""})
        # -- the register space: (base, bytearray) regions --
        xml = XML.encode()
        if zipped:
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
                z.writestr("SimU3V.xml", xml)
            blob, schema = buf.getvalue(), SCHEMA_ZIP
        else:
            blob, schema = xml, SCHEMA_XML
        abrm = bytearray(ABRM_SIZE)
        struct.pack_into("<I", abrm, ABRM_GENCP_VERSION, 0x00010000)
        for addr, s in ((ABRM_MANUFACTURER, "blobcap"), (ABRM_MODEL, "SimU3V"), (ABRM_FAMILY, "blobcap sim"),
                        (ABRM_DEVICE_VERSION, "1.0"), (ABRM_MANUFACTURER_INFO, "simulated"), (ABRM_SERIAL, serial),
                        (ABRM_USER_NAME, "")):
            abrm[addr:addr + 64] = _text(s)
        # capability: user name, timestamp, family name, SBRM (bits 0, 3, 8, 9; see the report on bit meanings)
        struct.pack_into("<Q", abrm, ABRM_CAPABILITY, (1 << 0) | (1 << 3) | (1 << 8) | (1 << 9))
        struct.pack_into("<I", abrm, ABRM_MAX_RESPONSE_MS, RESPONSE_MS)
        struct.pack_into("<Q", abrm, ABRM_MANIFEST_TABLE, MANIFEST_ADDR)
        struct.pack_into("<Q", abrm, ABRM_SBRM, SBRM_ADDR)
        struct.pack_into("<Q", abrm, ABRM_TIMESTAMP_INCREMENT, tick_ns)
        sbrm = bytearray(SBRM_SIZE)
        struct.pack_into("<I", sbrm, SBRM_U3V_VERSION, 0x00010000)
        struct.pack_into("<I", sbrm, SBRM_MAX_CMD, MAX_CMD_BYTES)
        struct.pack_into("<I", sbrm, SBRM_MAX_ACK, MAX_ACK_BYTES)
        struct.pack_into("<I", sbrm, SBRM_NUM_STREAMS, 1)
        struct.pack_into("<Q", sbrm, SBRM_SIRM, SIRM_ADDR)
        sirm = bytearray(SIRM_SIZE)
        struct.pack_into("<I", sirm, SIRM_INFO, 3 << 24)     # transfers aligned to 8 bytes
        struct.pack_into("<I", sirm, SIRM_REQ_LEADER, LEADER.size)
        struct.pack_into("<I", sirm, SIRM_REQ_TRAILER, TRAILER.size)
        manifest = bytearray(struct.pack("<Q", 1) + encode_manifest_entry(ManifestEntry((1, 0, 0), schema, XML_ADDR,
                                                                                       len(blob))))
        feats = bytearray(FEATURES_SIZE)
        self.regions = [(0, abrm), (SBRM_ADDR, sbrm), (SIRM_ADDR, sirm), (MANIFEST_ADDR, manifest),
                        (FEATURES_ADDR, feats), (XML_ADDR, bytearray(blob))]
        self.writable = [(ABRM_TIMESTAMP_LATCH, ABRM_TIMESTAMP_LATCH + 4), (ABRM_USER_NAME, ABRM_USER_NAME + 64),
                         (SIRM_ADDR + SIRM_CONTROL, SIRM_ADDR + SIRM_CONTROL + 4),
                         (SIRM_ADDR + SIRM_MAX_LEADER, SIRM_ADDR + SIRM_SIZE), (FEATURES_ADDR, FEATURES_ADDR + FEATURES_SIZE)]
        self.tick_ns = tick_ns
        self._boot_host_ns = time.monotonic_ns() - 3_600_000_000_000   # "booted an hour ago": far from the host
        for name, v in (("Width", SENSOR[0]), ("Height", SENSOR[1]), ("WidthMax", SENSOR[0]),
                        ("HeightMax", SENSOR[1]), ("PixelFormat", PIXEL_FORMATS_BY_NAME[default_format]),
                        ("GainRaw", 0), ("ExposureAuto", 2), ("GainAuto", 2), ("TriggerSource", 0)):
            self._put(name, v)
        self._put("ExposureTime", 10000.0)
        self._put("AcquisitionFrameRate", 30.0)
        self._update_payload()
        # -- state and faults --
        self.acks: deque[tuple[float, bytes]] = deque()     # (ready at, monotonic s; packet)
        self.acks_ready = threading.Condition(self.lock)
        self.stream: deque[bytes] = deque()
        self.streaming = False
        self.acquiring = False
        self.block_id = 0
        self.triggers = 0
        self.sent: OrderedDict[int, np.ndarray] = OrderedDict()
        self.captured_host_ns: dict[int, int] = {}
        self.request_ids: list[int] = []
        self.drop_payload: set[int] = set()
        self.unplug_at_block: int | None = None
        self.stall_at_block: int | None = None
        self.refuse: dict[int, int] = {}
        self.pending = 0
        self.pending_timeout_ms = 500
        self.pending_delay_ms = 150
        self.silent = 0
        self.stream_busy_ns = 0
        self._latched = 0
        self._premade: tuple[bytes, list[bytes]] | None = None

    @classmethod
    def from_url(cls, url: Any, **kwargs: Any) -> SimU3V:
        from hal.camera.usb import sim_source

        source = sim_source(url)
        if url["serial"] is not None:
            kwargs.setdefault("serial", url["serial"])
        return cls(source, **kwargs)

    # -- registers --

    def _region(self, address: int, length: int) -> tuple[bytearray, int] | None:
        for base, mem in self.regions:
            if base <= address and address + length <= base + len(mem):
                return mem, address - base
        return None

    def _put(self, name: str, value: Any) -> None:
        mem = self.regions[4][1]
        if name in FLOATS:
            struct.pack_into("<d", mem, F[name], float(value))
        else:
            struct.pack_into("<I", mem, F[name], int(value))

    def reg(self, name: str) -> Any:
        """A feature register's value (tests read the device's own view)."""
        mem = self.regions[4][1]
        return struct.unpack_from("<d" if name in FLOATS else "<I", mem, F[name])[0]

    def _sirm(self, offset: int) -> int:
        return struct.unpack_from("<I", self.regions[2][1], offset)[0]

    def _update_payload(self) -> None:
        size = self.reg("Width") * self.reg("Height") * _BPP[_NAME[self.reg("PixelFormat")]]
        self._put("PayloadSize", size)
        struct.pack_into("<Q", self.regions[2][1], SIRM_REQ_PAYLOAD, size)

    def _read_mem(self, address: int, length: int) -> tuple[int, bytes]:
        if address == ABRM_TIMESTAMP and length == 8:
            return Status.SUCCESS, struct.pack("<Q", self._latched)
        got = self._region(address, length)
        if got is None:
            return Status.INVALID_ADDRESS, b""
        mem, off = got
        return Status.SUCCESS, bytes(mem[off:off + length])

    def _write_mem(self, address: int, data: bytes) -> int:
        if address in self.refuse:
            return self.refuse[address]
        if not any(lo <= address and address + len(data) <= hi for lo, hi in self.writable):
            return Status.WRITE_PROTECT if self._region(address, len(data)) else Status.INVALID_ADDRESS
        if address == ABRM_TIMESTAMP_LATCH:
            self._latched = self._device_ticks()
            return Status.SUCCESS
        mem, off = self._region(address, len(data))
        if FEATURES_ADDR <= address < FEATURES_ADDR + FEATURES_SIZE:
            return self._write_feature(off, data)
        if address == SIRM_ADDR + SIRM_CONTROL:
            enable = struct.unpack("<I", data)[0] & 1
            if enable and not self._transfers_consistent():
                return Status.SI_REGISTERS_INCONSISTENT
            mem[off:off + len(data)] = data
            if enable and not self.streaming:
                self.block_id = 0
            self.streaming = bool(enable)
            if not enable:
                self.stream.clear()
            return Status.SUCCESS
        if self.streaming:
            return Status.ACCESS_DENIED                     # transfer sizes are fixed while streaming
        mem[off:off + len(data)] = data
        return Status.SUCCESS

    def _transfers_consistent(self) -> bool:
        payload = struct.unpack_from("<Q", self.regions[2][1], SIRM_REQ_PAYLOAD)[0]
        size, count = self._sirm(SIRM_PAYLOAD_SIZE), self._sirm(SIRM_PAYLOAD_COUNT)
        room = size * count + self._sirm(SIRM_FINAL1) + self._sirm(SIRM_FINAL2)
        return size > 0 and size % 8 == 0 and room >= payload and self._sirm(SIRM_MAX_LEADER) >= LEADER.size \
            and self._sirm(SIRM_MAX_TRAILER) >= TRAILER.size

    def _write_feature(self, off: int, data: bytes) -> int:
        names = [n for n, o in F.items() if o == off]
        if not names:
            return Status.INVALID_ADDRESS
        name = names[0]
        if name in READ_ONLY:
            return Status.WRITE_PROTECT
        if len(data) != (8 if name in FLOATS else 4):
            return Status.BAD_ALIGNMENT
        v = struct.unpack("<d" if name in FLOATS else "<I", data)[0]
        locked = {"Width", "Height", "OffsetX", "OffsetY", "PixelFormat"}
        if name in locked and self.acquiring:
            return Status.ACCESS_DENIED                     # the image format is locked while acquiring
        ok = {
            "Width": lambda: 16 <= v and v % 8 == 0 and self.reg("OffsetX") + v <= SENSOR[0],
            "Height": lambda: 2 <= v and v % 2 == 0 and self.reg("OffsetY") + v <= SENSOR[1],
            "OffsetX": lambda: v % 2 == 0 and v + self.reg("Width") <= SENSOR[0],
            "OffsetY": lambda: v % 2 == 0 and v + self.reg("Height") <= SENSOR[1],
            "PixelFormat": lambda: v in _NAME,
            "ExposureTime": lambda: 10 <= v <= 1e6,
            "GainRaw": lambda: 0 <= v <= 240,
            "AcquisitionFrameRate": lambda: 1 <= v <= 200,
            "ExposureAuto": lambda: v in (0, 2), "GainAuto": lambda: v in (0, 2),
            "TriggerMode": lambda: v in (0, 1), "TriggerSource": lambda: v in (0, 7),
            "TriggerSelector": lambda: v == 0, "AcquisitionMode": lambda: v in (0, 1),
            "AcquisitionFrameRateEnable": lambda: v in (0, 1),
        }.get(name, lambda: True)()
        if not ok:
            return Status.INVALID_PARAMETER
        if name == "AcquisitionStart":
            self.acquiring = True
        elif name == "AcquisitionStop":
            self.acquiring = False
            self.stream.clear()
        elif name == "TriggerSoftware":
            self.triggers += 1
        else:
            self._put(name, v)
            self._update_payload()
        return Status.SUCCESS

    # -- the control channel --

    def bulk_out(self, endpoint: int, data: bytes, timeout_ms: int) -> int:
        if endpoint != EP_CTRL_OUT:
            raise usb_error(errno.EPIPE, "Pipe error")
        now = time.monotonic()
        cmd = decode_packet(data)
        if cmd is None:
            return len(data)                                # not a U3VCP packet: a real device ignores it
        self.request_ids.append(cmd.request_id)
        if cmd.command == Cmd.READMEM:
            address, length = parse_readmem(cmd.scd)
            status, scd = self._read_mem(address, length) if length + 12 <= MAX_ACK_BYTES \
                else (Status.INVALID_PARAMETER, b"")
            ack = encode_packet(status, Cmd.READMEM_ACK, cmd.request_id, scd)
        elif cmd.command == Cmd.WRITEMEM:
            address, payload = parse_writemem(cmd.scd)
            status = self._write_mem(address, payload)
            ack = encode_packet(status, Cmd.WRITEMEM_ACK, cmd.request_id,
                                writemem_ack_scd(len(payload) if status == Status.SUCCESS else 0))
        else:
            ack = encode_packet(Status.NOT_IMPLEMENTED, cmd.command + 1, cmd.request_id)
        if not cmd.word & FLAG_REQUEST_ACK:
            return len(data)
        with self.acks_ready:
            if self.silent:
                self.silent -= 1
            elif self.pending:
                self.pending -= 1
                self.acks.append((now, encode_packet(Status.SUCCESS, Cmd.PENDING_ACK, cmd.request_id,
                                                     pending_ack_scd(self.pending_timeout_ms))))
                self.acks.append((now + self.pending_delay_ms / 1000, ack))
            else:
                self.acks.append((now, ack))
            self.acks_ready.notify_all()
        return len(data)

    def _control_in(self, length: int, timeout_ms: int) -> bytes:
        end = time.monotonic() + (timeout_ms or 1000) / 1000
        with self.acks_ready:
            while True:
                now = time.monotonic()
                if self.acks and self.acks[0][0] <= now:
                    packet = self.acks.popleft()[1]
                    if len(packet) > length:
                        raise usb_error(errno.EOVERFLOW, "Overflow")
                    return packet
                wait = (self.acks[0][0] if self.acks else end) - now
                if now >= end:
                    raise timeout_error()
                self.acks_ready.wait(max(0.0, min(wait, end - now)))

    # -- the stream channel --

    def _device_ticks(self) -> int:
        return (time.monotonic_ns() - self._boot_host_ns) // self.tick_ns

    def _make_block(self) -> None:
        """Queue the next block's transfers: leader, payload transfers, trailer."""
        w, h = self.reg("Width"), self.reg("Height")
        ox, oy = self.reg("OffsetX"), self.reg("OffsetY")
        fmt = self.reg("PixelFormat")
        block = self.block_id
        self.block_id += 1
        host_now = time.monotonic_ns()
        ticks = (host_now - self._boot_host_ns) // self.tick_ns
        self.captured_host_ns[block] = host_now
        if len(self.captured_host_ns) > 64:
            self.captured_host_ns.pop(min(self.captured_host_ns))
        if self.premade and self._premade is not None:
            payload_chunks = self._premade[1]
        else:
            roi = sensor_image(self.source.read().image)[oy:oy + h, ox:ox + w]
            self.sent[block] = roi
            while len(self.sent) > 8:
                self.sent.popitem(last=False)
            payload = encode_pixels(roi, _NAME[fmt])
            size, count = self._sirm(SIRM_PAYLOAD_SIZE), self._sirm(SIRM_PAYLOAD_COUNT)
            chunks = [payload[i * size:(i + 1) * size] for i in range(count)]
            rest = payload[size * count:]
            f1 = self._sirm(SIRM_FINAL1)
            if rest:
                chunks.append(rest[:f1])
                if rest[f1:]:
                    chunks.append(rest[f1:])
            payload_chunks = [c for c in chunks if c]
            if self.premade:
                self._premade = (payload, payload_chunks)
        nbytes = sum(len(c) for c in payload_chunks)
        self.stream.append(encode_leader(Leader(block, ticks, fmt, w, h, ox, oy)))
        if block == self.unplug_at_block:
            self.stream.append(b"UNPLUG")
        if block == self.stall_at_block:
            self.stream.append(b"STALL")
        for i, c in enumerate(payload_chunks):
            if not (i == 0 and block in self.drop_payload):
                self.stream.append(c)
        self.stream.append(encode_trailer(Trailer(block, Status.SUCCESS, nbytes, h)))

    def bulk_in(self, endpoint: int, length: int, timeout_ms: int) -> bytes:
        if endpoint == EP_CTRL_IN:
            return self._control_in(length, timeout_ms)
        if endpoint != EP_STREAM:
            time.sleep(min(timeout_ms or 1000, 200) / 1000)
            raise timeout_error()
        t0 = time.perf_counter_ns()
        with self.lock:
            if not self.stream:
                triggered = self.reg("TriggerMode") == 1
                source_ok = not triggered or (self.reg("TriggerSource") == 7 and self.triggers > 0) \
                    or self.reg("TriggerSource") == 0   # line 0: the simulated wire pulses every frame
                if self.streaming and self.acquiring and source_ok:
                    if triggered and self.reg("TriggerSource") == 7:
                        self.triggers -= 1
                    self._make_block()
            if not self.stream:
                self.lock.release()
                try:
                    time.sleep((timeout_ms or 1000) / 1000)
                finally:
                    self.lock.acquire()
                raise timeout_error()
            piece = self.stream.popleft()
            if piece == b"UNPLUG":
                self.unplugged = True
                self.stream.clear()
                raise usb_error(errno.ENODEV, "No such device (it may have been disconnected)")
            if piece == b"STALL":
                self.stream.clear()                        # the block in flight is lost with the halt
                self.stalled.add(EP_STREAM)
                raise usb_error(errno.EPIPE, "Pipe error")
            if len(piece) > length:
                self.stream.clear()
                raise usb_error(errno.EOVERFLOW, "Overflow")
            self.stream_busy_ns += time.perf_counter_ns() - t0
            return piece


PIXEL_FORMATS_BY_NAME = {v[0]: v[1] for v in PIXEL_FORMATS.values()}
