# SPDX-License-Identifier: MIT
"""C3D export (the biomechanics lab's binary marker file): the blobs and the joints per frame.

`C3dWriter` streams poses into a ``.c3d`` (`host.recording.export.exporting`, ``--c3d FILE``);
`c3d_header`, `c3d_parameters`, `c3d_frames` and `c3d_bytes` are its pure encoding; `read_c3d`
reads the format back (ours, and other writers' Intel files). Written here, from the C3D
format's own description (c3d.org, "The C3D File Format User Guide"); no C3D library at run time.

What is in the file
-------------------
The markers, axes and frame clock of the TRC export (`host.recording.trc`): 25 points,
``blob_<b>`` for the six blobs then ``joint_<j>`` for the 19 joints (POINT:LABELS), in
**OpenSim's frame, Y up**, (X, Y, Z) = (y, z, x) of the world (`OPENSIM_FROM_WORLD`: the subject
at heading 0 faces +X, right side +Z; POINT:X_SCREEN "+X", Y_SCREEN "+Y" tell viewers which way
is up), in **millimetres** (POINT:UNITS "mm", the C3D norm and what Pose2Sim's trc_to_c3d writes;
the TRC is in metres). One frame per capture instant at the capture rate (POINT:RATE), the first
pose frame 1; an instant lost on the way is a frame of gaps. **A gap** (a blob fusion did not
have, every joint of a pose without a body) is a point whose residual word is −1, the C3D's
"invalid point" (its coordinates 0, as the format's writers store them); a point that is there
has residual 0 and no camera bits (the format's "modelled point": the tracked and solved points
are estimates, not one camera ray's measurement).

Layout (512-byte blocks, Intel: little-endian integers, IEEE floats)
--------------------------------------------------------------------
* Block 1, the header: parameter block 2, key 0x50; points per frame; analog words 0; first
  frame 1; last frame (≤ 65535); max gap 0; scale −1.0 (negative: float data); data block;
  analog samples 0; the rate.
* Blocks 2…: the parameter section: 4 bytes (1, 0x50, its block count, processor 84 = Intel),
  then groups and parameters (name length, group id — negative for a group —, name, offset to the
  next item, then a parameter's type −1 char / 2 int16 / 4 float, its dimensions, data and
  description); the last item's offset is 0. Groups: POINT (USED, SCALE −1, RATE, DATA_START,
  FRAMES, UNITS, LABELS, DESCRIPTIONS, X_SCREEN, Y_SCREEN, LONG_FRAMES), ANALOG (USED 0, RATE 0),
  TRIAL (ACTUAL_START_FIELD, ACTUAL_END_FIELD: 32-bit frame numbers as two words, for takes over
  65535 frames; CAMERA_RATE), MANUFACTURER (COMPANY, SOFTWARE).
* Then the data: per frame, per point, four float32: x, y, z, residual word.

Live: the frame counts (header last frame, POINT:FRAMES, POINT:LONG_FRAMES,
TRIAL:ACTUAL_END_FIELD) are fixed-size fields rewritten in place, and the data padded to a
whole block, at every flush (about every second) and at close, so a run stopped by Ctrl-C or
killed leaves a file that reads, up to its last flush.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from host.recording.trc import MARKER_NAMES, FrameClock, pose_markers, to_file_axes

__all__ = ["BLOCK", "PROCESSOR_INTEL", "Param", "Group", "c3d_header", "c3d_parameters", "c3d_frames", "c3d_bytes",
           "marker_groups", "C3dWriter", "C3dData", "read_c3d", "parse_c3d"]

BLOCK = 512
PROCESSOR_INTEL = 84
KEY = 0x50
MM_PER_M = 1000.0
INVALID = -1.0

CHAR, BYTE, INT16, FLOAT = -1, 1, 2, 4


@dataclass(frozen=True)
class Param:
    """One parameter: type CHAR / BYTE / INT16 / FLOAT, its dimensions (() for a scalar; for
    chars the first is the string length) and its data already packed little-endian."""

    name: str
    type: int
    dims: tuple[int, ...]
    data: bytes
    desc: str = ""

    @staticmethod
    def int16(name: str, value: int | Sequence[int], desc: str = "", *, unsigned: bool = False) -> "Param":
        values = [value] if isinstance(value, int) else list(value)
        fmt = "H" if unsigned else "h"
        dims = () if isinstance(value, int) else (len(values),)
        return Param(name, INT16, dims, struct.pack(f"<{len(values)}{fmt}", *values), desc)

    @staticmethod
    def float32(name: str, value: float, desc: str = "") -> "Param":
        return Param(name, FLOAT, (), struct.pack("<f", value), desc)

    @staticmethod
    def chars(name: str, value: str | Sequence[str], desc: str = "") -> "Param":
        if isinstance(value, str):
            data = value.encode("ascii")
            return Param(name, CHAR, (len(data),), data, desc)
        items = [v.encode("ascii") for v in value]
        width = max([len(v) for v in items] + [1])
        if width > 255 or len(items) > 255:
            raise ValueError(f"C3D parameter {name}: {len(items)} strings of up to {width} characters do not fit")
        return Param(name, CHAR, (width, len(items)), b"".join(v.ljust(width) for v in items), desc)


@dataclass(frozen=True)
class Group:
    id: int
    name: str
    desc: str
    params: tuple[Param, ...]


def _name(name: str) -> bytes:
    raw = name.upper().encode("ascii")
    if not 1 <= len(raw) <= 127:
        raise ValueError(f"C3D name {name!r}: 1 to 127 characters")
    return raw


def _desc(desc: str) -> bytes:
    raw = desc.encode("ascii")
    if len(raw) > 255:
        raise ValueError(f"C3D description {desc!r}: at most 255 characters")
    return bytes([len(raw)]) + raw


def c3d_parameters(groups: Sequence[Group]) -> tuple[bytes, dict[str, int]]:
    """The parameter section, padded to whole blocks, and where each parameter's data starts in
    it (``"GROUP:NAME"`` -> byte offset from the section's start)."""
    body = bytearray()
    where: dict[str, int] = {}
    items: list[tuple[bytes, bytes, bytes | None, str | None]] = []  # head (len, id, name), rest, -, key
    for g in groups:
        items.append((struct.pack("<bb", len(_name(g.name)), -g.id) + _name(g.name), _desc(g.desc), None, None))
        for p in g.params:
            if len(p.dims) > 7 or any(not 0 <= d <= 255 for d in p.dims):
                raise ValueError(f"C3D parameter {g.name}:{p.name}: dimensions {p.dims}")
            expected = abs(p.type) * math.prod(p.dims)
            if len(p.data) != expected:
                raise ValueError(f"C3D parameter {g.name}:{p.name}: {len(p.data)} data bytes, dimensions say "
                                 f"{expected}")
            pre = struct.pack("<bB", p.type, len(p.dims)) + bytes(p.dims)
            items.append((struct.pack("<bb", len(_name(p.name)), g.id) + _name(p.name), pre + p.data + _desc(p.desc),
                          pre, f"{g.name}:{p.name}".upper()))
    for i, (head, rest, pre, key) in enumerate(items):
        body += head
        last = i == len(items) - 1
        body += struct.pack("<h", 0 if last else 2 + len(rest))   # offset: from this word to the next item
        if key is not None:
            where[key] = 4 + len(body) + len(pre)
        body += rest
    total = 4 + len(body)
    blocks = max(1, -(-total // BLOCK))
    if blocks > 255:
        raise ValueError("C3D parameter section over 255 blocks")
    section = struct.pack("<BBBB", 1, KEY, blocks, PROCESSOR_INTEL) + bytes(body)
    return section + bytes(blocks * BLOCK - len(section)), where


def c3d_header(*, points: int, first_frame: int, last_frame: int, rate: float, data_block: int,
               scale: float = -1.0, parameter_block: int = 2) -> bytes:
    """The 512-byte header block (module docstring)."""
    head = struct.pack("<BBHHHHHfHHf", parameter_block, KEY, points, 0, first_frame, min(last_frame, 0xFFFF), 0,
                       scale, data_block, 0, rate)
    return head + bytes(BLOCK - len(head))


def c3d_frames(points_mm: np.ndarray) -> bytes:
    """F×M×3 file-axes millimetres, NaN rows gaps -> the data words (x, y, z, residual float32
    per point; a gap 0, 0, 0, −1)."""
    pts = np.asarray(points_mm, dtype=float)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"C3D frames: expected F×M×3 points, got {pts.shape}")
    valid = np.isfinite(pts).all(axis=2)
    out = np.zeros(pts.shape[:2] + (4,), dtype="<f4")
    out[..., :3] = np.where(valid[..., None], pts, 0.0)
    out[..., 3] = np.where(valid, 0.0, INVALID)
    return out.tobytes()


def marker_groups(labels: Sequence[str], rate: float, frames: int, data_block: int,
                  descriptions: Sequence[str] | None = None) -> list[Group]:
    """The four groups of an export (module docstring) for `frames` frames."""
    descriptions = list(descriptions) if descriptions is not None else [""] * len(labels)
    if len(descriptions) != len(labels):
        raise ValueError("C3D: one description per label")
    return [
        Group(1, "POINT", "3-D point parameters", (
            Param.int16("USED", len(labels), "points per frame"),
            Param.float32("SCALE", -1.0, "negative: float data, residuals in mm"),
            Param.float32("RATE", rate, "frames per second"),
            Param.int16("DATA_START", data_block, "first block of the data"),
            Param.int16("FRAMES", min(frames, 0xFFFF), "frames (see TRIAL:ACTUAL_END_FIELD)", unsigned=True),
            Param.chars("UNITS", "mm", "point units"),
            Param.chars("LABELS", list(labels), "point labels"),
            Param.chars("DESCRIPTIONS", descriptions, "point descriptions"),
            Param.chars("X_SCREEN", "+X", "screen right"),
            Param.chars("Y_SCREEN", "+Y", "screen up"),
            Param.float32("LONG_FRAMES", float(frames), "frames, as a float"),
        )),
        Group(2, "ANALOG", "analog data parameters", (
            Param.int16("USED", 0, "analog channels"),
            Param.float32("RATE", 0.0, "analog samples per second"),
        )),
        Group(3, "TRIAL", "trial parameters", (
            Param.int16("ACTUAL_START_FIELD", (1, 0), "first frame, two 16-bit words", unsigned=True),
            Param.int16("ACTUAL_END_FIELD", (frames & 0xFFFF, frames >> 16), "last frame, two 16-bit words",
                        unsigned=True),
            Param.float32("CAMERA_RATE", rate, "capture rate"),
        )),
        Group(4, "MANUFACTURER", "what wrote this file", (
            Param.chars("COMPANY", "blobcap", ""),
            Param.chars("SOFTWARE", "blobcap-host", ""),
        )),
    ]


def _layout(labels: Sequence[str], rate: float, frames: int,
            descriptions: Sequence[str] | None) -> tuple[bytes, bytes, dict[str, int]]:
    """(header, parameter section, data offsets in the section) for `frames` frames."""
    section, _ = c3d_parameters(marker_groups(labels, rate, frames, 0, descriptions))   # its size
    data_block = 2 + len(section) // BLOCK
    section, where = c3d_parameters(marker_groups(labels, rate, frames, data_block, descriptions))
    assert 2 + len(section) // BLOCK == data_block
    header = c3d_header(points=len(labels), first_frame=1, last_frame=frames, rate=rate, data_block=data_block)
    return header, section, where


def c3d_bytes(labels: Sequence[str], rate: float, points_mm: np.ndarray,
              descriptions: Sequence[str] | None = None) -> bytes:
    """A whole C3D file: `labels`, `rate` (Hz), F×M×3 file-axes millimetres (NaN: gaps)."""
    pts = np.asarray(points_mm, dtype=float).reshape(-1, len(labels), 3)
    header, section, _ = _layout(labels, rate, len(pts), descriptions)
    data = c3d_frames(pts)
    return header + section + data + bytes(-len(data) % BLOCK)


def _descriptions() -> list[str]:
    return [("blob " if n.startswith("blob_") else "joint ") + n.split("_", 1)[1] for n in MARKER_NAMES]


class C3dWriter:
    """Streams poses into a C3D file (module docstring). stream: binary, seekable, at its start.
    fps: the capture rate."""

    def __init__(self, stream: BinaryIO, fps: float, *, max_fill_s: float = 60.0) -> None:
        self.stream = stream
        self.fps = float(fps)
        self.clock = FrameClock(self.fps, max_fill_s)
        self.frames = 0
        self.filled = 0
        self._labels = MARKER_NAMES
        self._desc = _descriptions()
        header, section, self._where = _layout(self._labels, self.fps, 0, self._desc)
        self._section_len = len(section)
        self._data_at = len(header) + len(section)
        stream.write(header + section)
        self._patched = -1
        self._empty = c3d_frames(np.full((1, len(self._labels), 3), np.nan))

    def write(self, pose: Any) -> None:
        gap = self.clock.place(pose.t_capture_ns)
        if gap is None:
            return
        mm = to_file_axes(pose_markers(pose)) * MM_PER_M
        self.stream.write(self._empty * gap + c3d_frames(mm[None]))
        self.frames += gap + 1
        self.filled += gap

    def flush(self) -> None:
        if self.frames != self._patched:
            end = self.stream.tell()
            self.stream.write(bytes(-end % BLOCK))     # whole blocks; the next frames write over it
            header, section, where = _layout(self._labels, self.fps, self.frames, self._desc)
            assert len(section) == self._section_len and where == self._where
            self.stream.seek(0)
            self.stream.write(header + section)      # the same size: only the counts differ
            self.stream.seek(end)
            self._patched = self.frames
        self.stream.flush()

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.stream.close()


# -- reading ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class C3dData:
    """A C3D file's points. points: F×M×3 in the file's axes and units, NaN where a point is
    invalid (residual < 0). residuals: F×M (−1 where invalid). params: GROUP -> NAME -> value (a
    str, a list of str, an int / float, or a numpy array)."""

    rate: float
    labels: tuple[str, ...]
    units: str
    first_frame: int
    points: np.ndarray
    residuals: np.ndarray
    params: dict[str, dict[str, Any]] = field(default_factory=dict)
    processor: int = PROCESSOR_INTEL

    def marker(self, label: str) -> np.ndarray:
        return self.points[:, self.labels.index(label)]


def _value(ptype: int, dims: tuple[int, ...], data: bytes) -> Any:
    if ptype == CHAR:
        if len(dims) <= 1:
            return data.decode("latin-1").rstrip()
        width = dims[0]
        count = math.prod(dims[1:])
        return [data[i * width:(i + 1) * width].decode("latin-1").rstrip() for i in range(count)]
    dtype = {BYTE: "<u1", INT16: "<i2", FLOAT: "<f4"}[ptype]
    arr = np.frombuffer(data, dtype=dtype)
    if not dims:
        return arr[0].item()
    return arr.reshape(tuple(reversed(dims))).copy() if len(dims) > 1 else arr.copy()


def _parameters(buf: bytes, start: int) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, bytes]], int]:
    """(values, raw data bytes, processor) of the parameter section at byte `start`."""
    if len(buf) < start + 4:
        raise ValueError("C3D: the file ends before its parameter section")
    _, _, blocks, processor = struct.unpack_from("<BBBB", buf, start)
    if processor != PROCESSOR_INTEL:
        raise ValueError(f"C3D processor type {processor}: only Intel (84) files are read here")
    end = min(len(buf), start + blocks * BLOCK)
    names: dict[int, str] = {}
    values: dict[int, dict[str, Any]] = {}
    raw: dict[int, dict[str, bytes]] = {}
    pos = start + 4
    while pos + 2 <= end:
        nchars, gid = struct.unpack_from("<bb", buf, pos)
        if nchars == 0 or gid == 0:
            break
        name = buf[pos + 2:pos + 2 + abs(nchars)].decode("latin-1").upper()
        at = pos + 2 + abs(nchars)
        offset, = struct.unpack_from("<h", buf, at)
        body = at + 2
        if gid < 0:
            names[-gid] = name
        else:
            ptype, ndims = struct.unpack_from("<bB", buf, body)
            dims = tuple(buf[body + 2:body + 2 + ndims])
            size = abs(ptype) * math.prod(dims)
            data = bytes(buf[body + 2 + ndims:body + 2 + ndims + size])
            values.setdefault(gid, {})[name] = _value(ptype, dims, data)
            raw.setdefault(gid, {})[name] = data
        if offset <= 0:
            break
        pos = at + offset
    by_name = {names.get(g, f"GROUP{g}"): v for g, v in values.items()}
    raw_by_name = {names.get(g, f"GROUP{g}"): v for g, v in raw.items()}
    for n in names.values():
        by_name.setdefault(n, {})
    return by_name, raw_by_name, processor


def _labels(point: dict[str, Any], n: int) -> list[str]:
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        if len(labels) >= n or key not in point:
            break
        value = point[key]
        labels += [value] if isinstance(value, str) else list(value)
    return (labels + [f"point{i + 1}" for i in range(len(labels), n)])[:n]


def parse_c3d(buf: bytes) -> C3dData:
    """A C3D file's bytes (Intel: ours, most labs') -> C3dData; analog data is skipped. ValueError
    if it is not one we can read."""
    if len(buf) < BLOCK or buf[1] != KEY:
        raise ValueError("not a C3D file: no 0x50 key in the header")
    pblock, _, n_points, analog_words, first, last, _, scale, dblock, _, rate = struct.unpack_from(
        "<BBHHHHHfHHf", buf, 0)
    params, raw, processor = _parameters(buf, (pblock - 1) * BLOCK)
    point = params.get("POINT", {})
    trial = raw.get("TRIAL", {})
    n_points = int(point.get("USED", n_points)) & 0xFFFF
    scale = float(point.get("SCALE", scale))
    rate = float(point.get("RATE", rate))
    dblock = int(point.get("DATA_START", dblock)) & 0xFFFF or dblock
    end = last
    if "ACTUAL_END_FIELD" in trial and len(trial["ACTUAL_END_FIELD"]) >= 4:
        lo, hi = struct.unpack_from("<HH", trial["ACTUAL_END_FIELD"])
        end = max(end, lo + (hi << 16))
    if "ACTUAL_START_FIELD" in trial and len(trial["ACTUAL_START_FIELD"]) >= 4:
        lo, hi = struct.unpack_from("<HH", trial["ACTUAL_START_FIELD"])
        first = lo + (hi << 16) or first
    n_frames = max(0, end - first + 1)
    is_float = scale < 0
    word = 4 if is_float else 2
    frame_bytes = (4 * n_points + analog_words) * word
    start = (dblock - 1) * BLOCK
    available = max(0, (len(buf) - start) // frame_bytes) if frame_bytes else 0
    if available < n_frames:
        raise ValueError(f"C3D: {n_frames} frames announced, the data holds {available}")
    data = np.frombuffer(buf, dtype="<f4" if is_float else "<i2", count=n_frames * frame_bytes // word,
                         offset=start).reshape(n_frames, -1)[:, :4 * n_points].reshape(n_frames, n_points, 4)
    if is_float:
        xyz = data[..., :3].astype(float)
        last_word = data[..., 3].astype(np.int32)
    else:
        xyz = data[..., :3].astype(float) * abs(scale)
        last_word = data[..., 3].astype(np.int32)
    invalid = (last_word < 0) | ~np.isfinite(xyz).all(axis=2)
    residuals = np.where(invalid, -1.0, (last_word & 0xFF) * abs(scale))
    xyz[invalid] = np.nan
    return C3dData(rate=rate, labels=tuple(_labels(point, n_points)), units=str(point.get("UNITS", "")),
                   first_frame=first, points=xyz, residuals=residuals, params=params, processor=processor)


def read_c3d(path: str | Path) -> C3dData:
    return parse_c3d(Path(path).read_bytes())
