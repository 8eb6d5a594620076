# SPDX-License-Identifier: MIT
"""TRC export (OpenSim's marker file, as Pose2Sim writes it): the blobs and the joints per frame.

`TrcWriter` streams poses into a ``.trc`` (`host.recording.export.exporting`, ``--trc FILE``);
`trc_header` and `trc_row` are its pure formatting; `read_trc` reads the format back (ours, and
OpenSim's and Pose2Sim's files). The marker set, its axes and the frame clock here are the C3D
export's too (`host.recording.c3d`).

Markers
-------
`MARKER_NAMES`, 25: the six blobs, ``blob_<b>`` for b in `hal.wire.BLOB_NAMES` (head, left_hand,
right_hand, left_foot, right_foot, torso), then the body's 19 joints, ``joint_<j>`` for j in
`host.body.JOINT_NAMES` (torso, neck, head, shoulders, hips, elbows, knees, wrists, ankles, hands,
feet) — the CSV export's names (``blob_head_x_m`` there). A blob is where the pose stream has it
(`PoseFrame.blobs_m`, what the body is solved from) in the frames where fusion had it
(``fused.valid``); a joint is the solved body's (``ik.joints_m``). **A blob not fused that frame,
or every joint of a pose without a body, is a gap**: empty fields here (OpenSim reads them as
NaN), residual −1 in the C3D; never zeros.

Axes and units
--------------
OpenSim's ground frame is **Y up**, X forward, Z to the right; blobcap's world is z up (right-
handed, metres) with the subject facing +y at heading 0, its right side at +x (`host.body`). The
files are written in OpenSim's frame::

    (X, Y, Z)_trc = (y, z, x)_world        OPENSIM_FROM_WORLD = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]

a cyclic permutation, so a proper rotation (det +1, right-handed), and the one Pose2Sim's own
.trc files use against their calibration's z-up world (``(y, z, x)``). It puts a subject standing
at heading 0 the way OpenSim's models stand (facing +X, right side +Z), so scaling and IK start
from the model's own orientation, not a quarter turn off. Units: **metres** (``Units m``, as
Pose2Sim writes), six decimals (1 µm).

File
----
Tab-separated, as OpenSim's TRCFileAdapter writes and reads it::

    PathFileType  4  (X/Y/Z)  <file name>
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    30  30  <NumFrames>  25  m  30  1  <NumFrames>
    Frame#  Time  blob_head  ''  ''  blob_left_hand  ...
    ''  ''  X1  Y1  Z1  X2  Y2  Z2  ...
    (a blank line)
    1  0.000000  x  y  z  ...

Every field after the first two of a row is followed by a tab (OpenSim's own layout), so a row
whose last marker is a gap still has its 2 + 3·25 fields for OpenSim's reader (which drops a
trailing empty field). Frames follow the capture clock: ``Frame#`` counts from 1, ``Time`` is
the capture time since the first pose (s); an instant lost on the way (no pose) is a row of gaps,
so the rows stay evenly spaced at the rate (gaps longer than `max_fill_s` are not filled: the
times then jump); a second pose for an instant already written is left out. The file starts at
the first pose. NumFrames (and OrigNumFrames) is a right-aligned fixed-width field (as in
OpenSim's example data: ``       151``), rewritten in place at every flush and at close — the
background sink flushes about every second and closes in a ``finally`` — so a run stopped by
Ctrl-C, or even killed, leaves a file that reads.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES

__all__ = ["MARKER_NAMES", "OPENSIM_FROM_WORLD", "pose_markers", "to_file_axes", "to_world_axes", "FrameClock",
           "trc_header", "trc_row", "rows_of", "TrcWriter", "TrcData", "read_trc", "parse_trc"]

MARKER_NAMES: tuple[str, ...] = tuple(f"blob_{b}" for b in BLOB_NAMES) + tuple(f"joint_{j}" for j in JOINT_NAMES)
"""The 25 markers of the TRC and C3D exports, in file order: 6 blobs, then 19 joints."""

N_BLOBS = len(BLOB_NAMES)

OPENSIM_FROM_WORLD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
"""3×3: world (z up, facing +y) -> OpenSim's frame (Y up, X forward, Z right): (x, y, z) -> (y, z, x)."""

assert round(float(np.linalg.det(OPENSIM_FROM_WORLD))) == 1

UNITS = "m"
COUNT_WIDTH = 10          # NumFrames / OrigNumFrames: right-aligned to this, rewritten in place
_DECIMALS = 6


def pose_markers(pose: Any) -> np.ndarray:
    """M×3 (MARKER_NAMES order) world metres of one pose; NaN rows are gaps: a blob fusion did
    not have this frame, every joint of a pose without a body, anything not finite."""
    out = np.full((len(MARKER_NAMES), 3), np.nan)
    blobs = np.asarray(pose.blobs_m, dtype=float)
    valid = np.asarray(pose.fused.valid, dtype=bool)
    out[:N_BLOBS][valid] = blobs[valid]
    if pose.ik is not None:
        out[N_BLOBS:] = np.asarray(pose.ik.joints_m, dtype=float)
    out[~np.isfinite(out).all(axis=1)] = np.nan
    return out


def to_file_axes(points_world: np.ndarray) -> np.ndarray:
    """…×3 world -> OpenSim's axes (the rows of OPENSIM_FROM_WORLD applied)."""
    return np.asarray(points_world, dtype=float) @ OPENSIM_FROM_WORLD.T


def to_world_axes(points_file: np.ndarray) -> np.ndarray:
    """…×3 in the files' axes -> world (z up)."""
    return np.asarray(points_file, dtype=float) @ OPENSIM_FROM_WORLD


class FrameClock:
    """Capture times -> file frames at `fps`. `place(t_ns)` gives the number of gap frames to
    write before this pose (0 when it follows the last one), or None when its instant is already
    written (or earlier). The first pose is frame 0; gaps longer than `max_fill` frames are not
    filled (`k` still follows the capture clock)."""

    def __init__(self, fps: float, max_fill_s: float = 60.0) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be > 0, not {fps!r}")
        self.fps = float(fps)
        self.period_ns = 1e9 / self.fps
        self.max_fill = round(max_fill_s * self.fps)
        self.t0_ns: int | None = None
        self.k = -1

    def place(self, t_ns: int) -> int | None:
        if self.t0_ns is None:
            self.t0_ns = int(t_ns)
        k = round((int(t_ns) - self.t0_ns) / self.period_ns)
        if k <= self.k:
            return None
        gap = k - self.k - 1
        self.k = k
        return gap if gap <= self.max_fill else 0

    def time_s(self, k: int) -> float:
        return k / self.fps


def _rate(fps: float) -> str:
    return format(float(fps), ".10g")


def trc_header(name: str, fps: float, labels: Sequence[str], frames: int, *, units: str = UNITS) -> str:
    """The five header lines and the blank line (module docstring), NumFrames = `frames`."""
    if any(c in name for c in "\t\r\n"):
        raise ValueError(f"TRC file name {name!r}: no tabs or line breaks")
    for label in labels:
        if not label or any(c.isspace() for c in label):
            raise ValueError(f"TRC marker name {label!r}: give a non-empty name without spaces or tabs")
    rate = _rate(fps)
    count = f"{frames:>{COUNT_WIDTH}d}"
    if len(count) != COUNT_WIDTH:
        raise ValueError(f"{frames} frames do not fit the TRC's NumFrames field")
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate}\t{rate}\t{count}\t{len(labels)}\t{units}\t{rate}\t1\t{count}",
        "Frame#\tTime\t" + "".join(f"{label}\t\t\t" for label in labels),
        "\t\t" + "".join(f"X{i}\tY{i}\tZ{i}\t" for i in range(1, len(labels) + 1)),
        "",
    ]
    return "\n".join(lines) + "\n"


def trc_row(frame: int, time_s: float, points: np.ndarray) -> str:
    """One data line: Frame#, Time, then x y z per marker (file axes and units, already
    converted); a marker with any non-finite coordinate is three empty fields."""
    parts = [str(int(frame)), f"{time_s:.{_DECIMALS}f}"]
    cells = []
    for p in np.asarray(points, dtype=float).reshape(-1, 3):
        if np.isfinite(p).all():
            cells.append(f"{p[0]:.{_DECIMALS}f}\t{p[1]:.{_DECIMALS}f}\t{p[2]:.{_DECIMALS}f}\t")
        else:
            cells.append("\t\t\t")
    return "\t".join(parts) + "\t" + "".join(cells) + "\n"


class TrcWriter:
    """Streams poses into a TRC file (module docstring). stream: binary, seekable, at its start.
    fps: the capture rate. name: the file name for the header (default: the stream's)."""

    def __init__(self, stream: BinaryIO, fps: float, *, name: str | None = None, max_fill_s: float = 60.0) -> None:
        self.stream = stream
        self.fps = float(fps)
        self.name = name if name is not None else os.path.basename(str(getattr(stream, "name", "blobcap.trc")))
        self.clock = FrameClock(self.fps, max_fill_s)
        self.frames = 0
        self.filled = 0
        self._empty = np.full((len(MARKER_NAMES), 3), np.nan)
        self._header_len = len(self._header())
        stream.write(self._header())
        self._patched = 0

    def _header(self) -> bytes:
        return trc_header(self.name, self.fps, MARKER_NAMES, self.frames).encode("ascii")

    def _row(self, k: int, points_world: np.ndarray) -> bytes:
        self.frames += 1
        return trc_row(self.frames, self.clock.time_s(k), to_file_axes(points_world)).encode("ascii")

    def write(self, pose: Any) -> None:
        gap = self.clock.place(pose.t_capture_ns)
        if gap is None:
            return
        k = self.clock.k
        out = [self._row(k - gap + i, self._empty) for i in range(gap)]
        self.filled += gap
        out.append(self._row(k, pose_markers(pose)))
        self.stream.write(b"".join(out))

    def flush(self) -> None:
        if self.frames != self._patched:
            end = self.stream.tell()
            header = self._header()
            assert len(header) == self._header_len
            self.stream.seek(0)
            self.stream.write(header)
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
class TrcData:
    """A TRC file's content. points: F×M×3 in the file's axes and units, NaN where a marker is a
    gap. header: the DataRate line's keys -> values (strings, as written)."""

    name: str
    rate: float
    units: str
    labels: tuple[str, ...]
    frame_numbers: np.ndarray
    times_s: np.ndarray
    points: np.ndarray
    header: dict[str, str] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """NumFrames as the header says (the rows read may be more in a file cut short)."""
        return int(self.header["NumFrames"])

    def marker(self, label: str) -> np.ndarray:
        return self.points[:, self.labels.index(label)]


def parse_trc(text: str) -> TrcData:
    """A TRC file's text (tab-separated; OpenSim's, Pose2Sim's, ours) -> TrcData. ValueError if it
    is not one."""
    lines = text.splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise ValueError("not a TRC file: no PathFileType line")
    first = lines[0].split("\t")
    name = first[3].strip() if len(first) > 3 else ""
    keys = [k.strip() for k in lines[1].split("\t") if k.strip()]
    values = [v.strip() for v in lines[2].split("\t") if v.strip()]
    if len(keys) != len(values) or "NumMarkers" not in keys:
        raise ValueError(f"TRC header: {len(keys)} keys but {len(values)} values")
    header = dict(zip(keys, values))
    n_markers = int(header["NumMarkers"])
    labels = [c.strip() for c in lines[3].split("\t") if c.strip()]
    if labels[:2] != ["Frame#", "Time"] or len(labels) != n_markers + 2:
        raise ValueError(f"TRC marker line: expected Frame#, Time and {n_markers} names, got {len(labels) - 2}")
    labels = labels[2:]
    width = 2 + 3 * n_markers
    frames, times, rows = [], [], []
    for number, line in enumerate(lines[5:], start=6):
        if not line.strip():
            if rows:
                break                  # a blank line after the data ends it (OpenSim's reading)
            continue
        cells = line.split("\t")
        while len(cells) > width and cells[-1].strip() == "":
            cells.pop()                # the trailing tab (OpenSim's layout)
        if len(cells) != width:
            raise ValueError(f"TRC line {number}: {len(cells)} fields, expected {width}")
        frames.append(int(cells[0]))
        times.append(float(cells[1]))
        rows.append([float(c) if c.strip() else math.nan for c in cells[2:]])
    points = np.array(rows, dtype=float).reshape(len(rows), n_markers, 3)
    # A marker is there only with all three coordinates (as OpenSim reads it).
    points[~np.isfinite(points).all(axis=2)] = np.nan
    return TrcData(name=name, rate=float(header.get("DataRate", "nan")), units=header.get("Units", ""),
                   labels=tuple(labels), frame_numbers=np.array(frames, dtype=int), times_s=np.array(times),
                   points=points, header=header)


def read_trc(path: str | Path) -> TrcData:
    return parse_trc(Path(path).read_text(encoding="utf-8", errors="strict"))


def rows_of(poses: Iterable[Any], fps: float) -> list[tuple[int, float, np.ndarray]]:
    """What `TrcWriter` writes for `poses`, as (Frame#, Time, M×3 world m with NaN gaps) — the
    file's rows before formatting (the C3D export's frames too)."""
    clock = FrameClock(fps)
    out: list[tuple[int, float, np.ndarray]] = []
    empty = np.full((len(MARKER_NAMES), 3), np.nan)
    for pose in poses:
        gap = clock.place(pose.t_capture_ns)
        if gap is None:
            continue
        for i in range(gap):
            out.append((len(out) + 1, clock.time_s(clock.k - gap + i), empty))
        out.append((len(out) + 1, clock.time_s(clock.k), pose_markers(pose)))
    return out
