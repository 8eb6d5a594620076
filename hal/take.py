# SPDX-License-Identifier: MIT
"""Takes: a camera's frames recorded to a directory, and read back (``replay://DIR``).

One module holds both directions, so the writer and the reader cannot disagree. A take is a
directory::

    take.toml            manifest (below)
    timestamps.csv       header "seq,t_capture_ns" (",t_host_ns" when synced), one row per frame
    frames/000000.png    format "png": one lossless PNG per frame, named by frame index (not seq)
    frames.avi           format "mjpg": all frames in one Motion-JPEG AVI (lossy, ~10x smaller)
    rig.toml             sim:// takes only: the simulated rig (hal.calibration.Rig, anipose TOML)
    truth.npz            sim:// takes only: Truth.as_record() of every frame, stacked (axis 0 = frame)
    labels/000000.png    sim:// takes only: each frame's H×W part-label image (8-bit PNG)

Row i of ``timestamps.csv`` belongs to frame i: ``seq`` is the source's sequence number (gaps
mean frames the source lost), ``t_capture_ns`` its capture instant on the recording machine's
CLOCK_MONOTONIC, integer ns, and, when the recorder was synced to a host
(``blobcap-edge record --sync udp://HOST:PORT``), ``t_host_ns`` the same instant on that host's
clock. The manifest's ``timeline`` names the clock a replay places the take by: takes with the
same timeline were recorded on one clock and play in step (`hal.camera.replay`). ``truth.npz`` holds the arrays ``t_s`` (N), ``camera`` (N),
``blob_centres_m`` (N×6×3), ``joints_m`` (N×12×3), ``visible_px`` (N×6), ``own_px`` (N×6) and
``centroid_px`` (N×6×2), as `hal.sim.truth.Truth` defines them.

The manifest ``take.toml``::

    take_format = 1              # this layout's version
    blobcap = "0.1.0"            # the version that wrote it
    camera = "sim://?camera=0"   # the URL recorded from
    width = 640                  # px
    height = 480                 # px
    fps = 30.0                   # the camera's nominal rate
    frames = 90                  # frames written (updated while recording, final at close)
    format = "png"               # "png" (lossless) or "mjpg" (lossy)
    closed = true                # the writer closed the take (false: still recording, or crashed)
    ended = "frames"             # why recording stopped: frames, stopped, end of stream, error
    created = "2025-01-01T12:00:00Z"  # UTC, when recording began
    camera_index = 0             # sim:// takes only: which camera of rig.toml this is
    truth = true                 # truth.npz present
    labels = true                # labels/ present
    timeline = "monotonic:35f6..."   # the recorded times' clock: this PC's CLOCK_MONOTONIC
                                 # (hal.clock.clock_id), or "host:..." with a t_host_ns column

Crash safety: each frame's image (and label image) is written, then its timestamp row, and the
CSV is flushed after every row, so a row always has its image. The manifest and ``truth.npz``
are rewritten atomically every ``flush_every`` frames and at close. The reader trusts the rows
of ``timestamps.csv`` for the frame count (a crashed take's manifest may lag), gives ground truth
for the frames ``truth.npz`` covers, and ignores a torn last row. An AVI that was never closed
may lose its last frames; the PNG format loses nothing.
"""

from __future__ import annotations

import csv
import datetime as _dt
import logging
import math
import os
import shutil
import threading
import tomllib
import zipfile
import zlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import hal
from hal import tomlw
from hal.calibration import Rig
from hal.config import from_table
from hal.camera._convert import as_bgr
from hal.clock import clock_id
from hal.errors import ConfigError, DeviceError, EndOfStream
from hal.sim.truth import JOINT_NAMES, Truth
from hal.wire import BLOB_NAMES

__all__ = ["TakeInfo", "TakeWriter", "Take", "record", "is_take", "open_video", "MANIFEST", "TAKE_FORMAT"]

logger = logging.getLogger(__name__)

TAKE_FORMAT = 1
MANIFEST = "take.toml"
TIMESTAMPS = "timestamps.csv"
FRAMES_DIR = "frames"
FRAMES_AVI = "frames.avi"
RIG = "rig.toml"
TRUTH = "truth.npz"
LABELS_DIR = "labels"
FORMATS = ("png", "mjpg")
# Everything a take consists of; --force removes exactly these, never other files.
_TAKE_ENTRIES = (MANIFEST, TIMESTAMPS, FRAMES_DIR, FRAMES_AVI, RIG, TRUTH, LABELS_DIR)
_TRUTH_KEYS = ("t_s", "camera", "blob_centres_m", "joints_m", "visible_px", "own_px", "centroid_px")
# Each truth array's shape after the frame axis (Truth.as_record of one frame).
_TRUTH_SHAPES = {"t_s": (), "camera": (), "blob_centres_m": (len(BLOB_NAMES), 3), "joints_m": (len(JOINT_NAMES), 3),
                 "visible_px": (len(BLOB_NAMES),), "own_px": (len(BLOB_NAMES),), "centroid_px": (len(BLOB_NAMES), 2)}
_MJPG_QUALITY = 95
# Frames are stored PNGs by default (level 0, no filter): a 640×480 frame encodes in ~1.6 ms and
# decodes in ~1.3 ms, against ~30 and ~10 ms at level 1 (a camera's sensor noise leaves little to
# compress: 520 kB instead of 920), so recording keeps up with the camera and a take replays, or
# is processed offline, faster than real time. --png-level trades that for disk.
_FRAME_FILTER = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
# Label images are flat areas of a few values: level 1 shrinks them ~50x for little time.
_LABEL_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
DEFAULT_PNG_LEVEL = 0


def frame_name(index: int) -> str:
    """The file name of frame `index` in ``frames/`` and ``labels/``."""
    return f"{index:06d}.png"


def is_take(path: str | Path) -> bool:
    """True if `path` is a take directory (holds a ``take.toml``)."""
    return (Path(path) / MANIFEST).is_file()


def _integer_from(lo: int) -> Callable[[Any], int]:
    def read(value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            raise ValueError(f"{_shown(value)} is not an integer >= {lo}")
        return value
    return read


def _frame_rate(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{_shown(value)} is not a frame rate above 0")
    return float(value)


@dataclass(frozen=True)
class TakeInfo:
    """A take's manifest. size: (width, height) px; fps: nominal frame rate; frames: count."""

    camera: str
    size: tuple[int, int]
    fps: float = field(metadata={"read": _frame_rate})
    frames: int = field(metadata={"read": _integer_from(0)})
    format: str
    closed: bool
    ended: str = ""
    created: str = ""
    blobcap: str = hal.__version__
    camera_index: int | None = field(default=None, metadata={"read": _integer_from(0)})
    truth: bool = False
    labels: bool = False
    timeline: str = ""

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ValueError(f"take format {self.format!r} is not one of {'|'.join(FORMATS)}")

    @property
    def lossless(self) -> bool:
        return self.format == "png"

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "take_format": TAKE_FORMAT, "blobcap": self.blobcap, "camera": self.camera,
            "width": int(self.size[0]), "height": int(self.size[1]), "fps": float(self.fps),
            "frames": int(self.frames), "format": self.format, "closed": bool(self.closed),
            "ended": self.ended, "created": self.created,
        }
        if self.camera_index is not None:
            data["camera_index"] = int(self.camera_index)
        data["truth"] = bool(self.truth)
        data["labels"] = bool(self.labels)
        if self.timeline:
            data["timeline"] = self.timeline
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str) -> "TakeInfo":
        """The manifest's values, read by `hal.config.from_table` (TakeInfo's fields, with
        ``width`` and ``height`` for `size`), each checked for its type and range: int() and
        bool() would take ``width = inf`` (OverflowError), ``width = -1`` or ``closed = "false"``."""
        version = data.get("take_format")
        if version != TAKE_FORMAT:
            raise ConfigError(f"take {source}: take_format {_shown(version)} is not {TAKE_FORMAT}; "
                              f"record it again with this blobcap ({hal.__version__})")
        where = f"take {source}: {MANIFEST}"
        frame = from_table(_Frame, {k: data[k] for k in ("width", "height") if k in data}, where)
        table = {k: v for k, v in data.items() if k not in ("take_format", "width", "height")}
        given = {} if "blobcap" in table else {"blobcap": ""}       # a take that does not say
        return from_table(cls, table, where, size=(frame.width, frame.height), **given)


@dataclass(frozen=True)
class _Frame:
    """The manifest's image size, TakeInfo.size."""

    width: int = field(metadata={"read": _integer_from(1)})
    height: int = field(metadata={"read": _integer_from(1)})


def _atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a reader (or a crash) sees the old file or the new, never half."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _frame_params(level: int) -> list[int]:
    return [cv2.IMWRITE_PNG_COMPRESSION, int(level), *(_FRAME_FILTER if level == 0 else [])]


def _encode_png(image: np.ndarray, what: str, params: list[int] = _LABEL_PARAMS) -> bytes:
    ok, buf = cv2.imencode(".png", image, params)
    if not ok:
        raise DeviceError(f"{what}: OpenCV could not encode the image as PNG")
    return buf.tobytes()


def _prepare_dir(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"take {out}: exists and is not a directory; choose another output directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise ConfigError(f"take {out}: directory is not empty; choose another output directory "
                              f"or use --force to replace the take in it")
        # Remove only what a take consists of: --force on a wrong path must not wipe a home directory.
        for name in _TAKE_ENTRIES:
            entry = out / name
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            elif entry.exists() or entry.is_symlink():
                entry.unlink()
    out.mkdir(parents=True, exist_ok=True)


class TakeWriter:
    """Writes frames into a take directory as they come; see the module docstring for the layout.

    Use as a context manager: leaving the block closes the take (also on Ctrl-C or an error), so
    what was written is a valid take. `rig` and `camera_index` come from a sim:// camera; ground
    truth is taken from ``frame.meta["truth"]`` when the first frame has it. host_time: maps a
    capture instant onto a host's clock (the recorder's clock sync, `hal.clocksync.SyncClient`)
    for the ``t_host_ns`` column, with `host_timeline` naming that clock; None: this PC's clock only.
    """

    def __init__(self, out: str | Path, *, camera_url: str, fps: float, size: tuple[int, int] = (0, 0),
                 lossless: bool = True, rig: Rig | None = None, camera_index: int | None = None,
                 force: bool = False, flush_every: int = 30, host_time: Callable[[int], int] | None = None,
                 host_timeline: str = "", png_level: int = DEFAULT_PNG_LEVEL) -> None:
        if flush_every < 1:
            raise ValueError(f"flush_every must be >= 1, not {flush_every}")
        if not 0 <= png_level <= 9:
            raise ValueError(f"png_level must be 0 (stored, fastest) to 9 (smallest), not {png_level}")
        self._png_params = _frame_params(png_level)
        self.path = Path(out)
        self.camera_url = camera_url
        self.fps = float(fps)
        self.size = (int(size[0]), int(size[1]))
        self.format = "png" if lossless else "mjpg"
        self.camera_index = camera_index
        self.flush_every = flush_every
        self.frames = 0
        self.closed = False
        self.host_time = host_time
        self.timeline = host_timeline if host_time is not None else f"monotonic:{clock_id():016x}"
        self._created = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
        self._truth: list[dict[str, Any]] | None = None  # None: this take has no ground truth
        self._labels = False
        self._video: cv2.VideoWriter | None = None
        self._ended = ""
        try:
            _prepare_dir(self.path, force)
            if lossless:
                (self.path / FRAMES_DIR).mkdir()
            if rig is not None:
                rig.dump(self.path / RIG)
            self._csv = open(self.path / TIMESTAMPS, "w", encoding="ascii", newline="")
            self._csv.write("seq,t_capture_ns,t_host_ns\n" if host_time is not None else "seq,t_capture_ns\n")
            self._csv.flush()
            self._write_manifest(ended="")
        except OSError as exc:
            self._abandon()
            raise ConfigError(f"take {self.path}: cannot write it ({exc.strerror or exc})") from exc

    def _abandon(self) -> None:
        csv_file = getattr(self, "_csv", None)
        if csv_file is not None:
            csv_file.close()
        self.closed = True

    @property
    def info(self) -> TakeInfo:
        return TakeInfo(camera=self.camera_url, size=self.size, fps=self.fps, frames=self.frames, format=self.format,
                        closed=self.closed, ended=self._ended, created=self._created,
                        camera_index=self.camera_index, truth=self._truth is not None, labels=self._labels,
                        timeline=self.timeline)

    def write(self, frame: Any) -> None:
        """Append one `hal.camera.Frame` (image, seq, t_capture_ns, meta)."""
        if self.closed:
            raise ValueError(f"take {self.path}: already closed")
        try:
            self._write(frame)
        except DeviceError:
            raise
        except OSError as exc:
            raise DeviceError(f"take {self.path}: cannot write frame {self.frames} ({exc.strerror or exc}); "
                              f"is the disk full?") from exc

    def _write(self, frame: Any) -> None:
        image = frame.image
        h, w = image.shape[:2]
        if self.frames == 0:
            self.size = (w, h)
            self._truth = [] if isinstance(frame.meta.get("truth"), Truth) else None
        elif (w, h) != self.size:
            raise DeviceError(f"take {self.path}: frame {self.frames} is {w}×{h}, the take is "
                              f"{self.size[0]}×{self.size[1]}; a camera must not change size while recording")
        index = self.frames
        if self.format == "png":
            _atomic_write(self.path / FRAMES_DIR / frame_name(index),
                          _encode_png(image, f"take {self.path}", self._png_params))
        else:
            self._write_video(image)
        if self._truth is not None:
            truth = frame.meta.get("truth")
            if not isinstance(truth, Truth):
                raise ValueError(f"take {self.path}: frame {index} has no ground truth, earlier frames had")
            self._truth.append(truth.as_record())
            if truth.labels is not None:
                if index == 0:
                    (self.path / LABELS_DIR).mkdir(exist_ok=True)
                    self._labels = True
                if self._labels:
                    labels = np.ascontiguousarray(truth.labels, dtype=np.uint8)
                    _atomic_write(self.path / LABELS_DIR / frame_name(index),
                                  _encode_png(labels, f"take {self.path}"))
        # The row last: a row in the CSV promises that the frame's files are complete.
        host = f",{int(self.host_time(int(frame.t_capture_ns)))}" if self.host_time is not None else ""
        self._csv.write(f"{int(frame.seq)},{int(frame.t_capture_ns)}{host}\n")
        self._csv.flush()
        self.frames += 1
        if self.frames % self.flush_every == 0:
            self.flush()

    def _write_video(self, image: np.ndarray) -> None:
        if self._video is None:
            path = str(self.path / FRAMES_AVI)
            # OpenCV's own MJPEG muxer: no FFmpeg needed to write, same output on every machine.
            video = cv2.VideoWriter(path, cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"),
                                    self.fps if self.fps > 0 else 30.0, self.size)
            if not video.isOpened():
                raise DeviceError(f"take {self.path}: OpenCV cannot write {path}; record --lossless instead")
            video.set(cv2.VIDEOWRITER_PROP_QUALITY, _MJPG_QUALITY)
            self._video = video
        self._video.write(image)

    def flush(self) -> None:
        """Rewrite the manifest and truth.npz with everything written so far (atomically)."""
        self._write_manifest(ended="")
        self._write_truth()

    def _write_manifest(self, ended: str) -> None:
        self._ended = ended
        _atomic_write(self.path / MANIFEST, tomlw.dumps(self.info.to_dict()).encode("utf-8"))

    def _write_truth(self) -> None:
        if not self._truth:
            return
        arrays = {k: np.stack([r[k] for r in self._truth]) for k in _TRUTH_KEYS}
        tmp = self.path / (TRUTH + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, self.path / TRUTH)

    def close(self, ended: str = "frames") -> TakeInfo:
        """Finish the take: flush everything and mark the manifest closed. Safe to call twice."""
        if self.closed:
            return self.info
        try:
            if self._video is not None:
                self._video.release()
            self._csv.close()
            self._write_truth()
            self.closed = True
            self._write_manifest(ended=ended)
        except OSError as exc:
            raise DeviceError(f"take {self.path}: cannot finish it ({exc.strerror or exc}); is the disk full?") from exc
        finally:
            self.closed = True
        return self.info

    def __enter__(self) -> "TakeWriter":
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: object) -> None:
        if exc_type is None:
            self.close()
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted")
        else:
            self.close(f"error: {exc}")


def record(camera: Any, out: str | Path, frames: int | None = None, *, lossless: bool = True,
           force: bool = False, stop: threading.Event | None = None,
           progress: Callable[[int, int | None], None] | None = None, flush_every: int = 30,
           host_time: Callable[[int], int] | None = None, host_timeline: str = "",
           png_level: int = DEFAULT_PNG_LEVEL) -> TakeInfo:
    """Record `frames` frames (None: until the source ends or `stop` is set) from an open camera.

    The camera stays open (the caller owns it). `progress(done, total)` is called after each
    frame. A sim:// camera's ``rig``, ``camera_index`` and per-frame ground truth are kept. Ctrl-C
    (KeyboardInterrupt) closes the take before propagating, so it stays valid. Returns the
    manifest; its ``ended`` says why recording stopped ("frames", "stopped", "end of stream").
    host_time, host_timeline: see `TakeWriter` (a recorder synced to a host). png_level: the
    frames' PNG compression (0 stored: fastest to write and read; 9 smallest).
    """
    if frames is not None and frames < 0:
        raise ValueError(f"frames must be >= 0, not {frames}")
    writer = TakeWriter(out, camera_url=camera.url, fps=camera.fps, size=camera.size, lossless=lossless,
                        rig=getattr(camera, "rig", None), camera_index=getattr(camera, "camera_index", None),
                        force=force, flush_every=flush_every, host_time=host_time, host_timeline=host_timeline,
                        png_level=png_level)
    ended = "frames"
    with writer:
        while frames is None or writer.frames < frames:
            if stop is not None and stop.is_set():
                ended = "stopped"
                break
            try:
                frame = camera.read()
            except EndOfStream:
                ended = "end of stream"
                break
            writer.write(frame)
            if progress is not None:
                progress(writer.frames, frames)
        writer.close(ended)
    return writer.info


def _shown(value: Any, limit: int = 60) -> str:
    """`value`'s repr (or an exception's message) on one line, short enough for an error line."""
    text = " ".join((str(value) if isinstance(value, BaseException) else repr(value)).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


_INT64 = (-(2 ** 63), 2 ** 63 - 1)


def _read_timestamps(path: Path, source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    try:
        with open(path, encoding="ascii", newline="") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise ConfigError(f"take {source}: no {TIMESTAMPS}; it is not a complete take") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:   # csv.Error: a NUL byte, a huge field
        raise ConfigError(f"take {source}: cannot read {TIMESTAMPS} ({_shown(exc, 120)})") from exc
    header = [c.strip() for c in rows[0]] if rows else []
    if header not in (["seq", "t_capture_ns"], ["seq", "t_capture_ns", "t_host_ns"]):
        raise ConfigError(f"take {source}: {TIMESTAMPS} does not start with the header seq,t_capture_ns "
                          f"(or seq,t_capture_ns,t_host_ns)")
    width = len(header)
    values: list[tuple[int, ...]] = []
    for n, row in enumerate(rows[1:], start=2):
        try:
            numbers = tuple(int(c) for c in row)
            if len(numbers) != width or not all(_INT64[0] <= v <= _INT64[1] for v in numbers):
                raise ValueError   # the columns are int64 ns
        except ValueError:
            if n == len(rows):  # a torn last row: the recorder died while writing it
                logger.warning("take %s: ignoring the torn last row of %s", source, TIMESTAMPS)
                break
            raise ConfigError(f"take {source}: {TIMESTAMPS} line {n} is not {width} integers: {','.join(row)!r}") from None
        values.append(numbers)
    table = np.asarray(values, dtype=np.int64).reshape(-1, width)
    return table[:, 0].copy(), table[:, 1].copy(), table[:, 2].copy() if width == 3 else None


def _read_truth(path: Path, source: str) -> dict[str, np.ndarray]:
    """truth.npz's arrays, checked against `_TRUTH_SHAPES` now, so that a damaged file is one
    error at open and not an IndexError from `Take.truth` in the middle of a replay."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            if not isinstance(npz, np.lib.npyio.NpzFile):
                raise ConfigError(f"take {source}: {TRUTH} holds a bare array, not a take's ground truth; "
                                  f"record the take again")
            missing = [k for k in _TRUTH_KEYS if k not in npz.files]
            if missing:
                raise ConfigError(f"take {source}: {TRUTH} has no {', '.join(missing)}; record the take again")
            truth = {k: npz[k] for k in _TRUTH_KEYS}
    except ConfigError:
        raise
    # What a cut or flipped zip raises, from zipfile, zlib and numpy's .npy header parser.
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as exc:
        raise ConfigError(f"take {source}: cannot read {TRUTH} ({_shown(exc, 120)}); record the take again") from None
    for key, tail in _TRUTH_SHAPES.items():
        a = truth[key]
        if a.ndim != 1 + len(tail) or a.shape[1:] != tail or a.dtype.kind not in "iuf":
            want = ", ".join(["N", *map(str, tail)])
            raise ConfigError(f"take {source}: {TRUTH} {key} is {a.dtype} {a.shape}, not ({want}) numbers; "
                              f"record the take again")
    if len({len(a) for a in truth.values()}) != 1:
        raise ConfigError(f"take {source}: {TRUTH} arrays of different lengths "
                          f"({', '.join(f'{k} {len(a)}' for k, a in truth.items())}); record the take again")
    return truth


class Take:
    """A take directory opened for reading.

    seq, t_capture_ns: N int64 each, as recorded; t_host_ns: N int64 on the synced host's clock, or
    None. rig: the sim rig or None. len(take) = N frames. timeline and recorded_ns: the clock a
    replay places the take by and the frames' instants on it.
    Raises ConfigError naming the file when the take is missing or malformed.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        source = str(self.path)
        manifest = self.path / MANIFEST
        try:
            data = tomllib.loads(manifest.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"take {source}: no {MANIFEST}; give a directory written by blobcap-edge record") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"take {source}: cannot read {MANIFEST} ({exc})") from exc
        self.info = TakeInfo.from_dict(data, source)
        self.seq, self.t_capture_ns, self.t_host_ns = _read_timestamps(self.path / TIMESTAMPS, source)
        if not self.info.closed:
            logger.warning("take %s was not closed (still recording, or the recorder crashed); "
                           "reading the %d frames it has", source, len(self.seq))
        self.rig = Rig.load(self.path / RIG) if (self.path / RIG).is_file() else None
        self._truth: dict[str, np.ndarray] | None = None
        if (self.path / TRUTH).is_file():
            self._truth = _read_truth(self.path / TRUTH, source)

    def __len__(self) -> int:
        return len(self.seq)

    def __repr__(self) -> str:
        return f"<Take {self.path} {len(self)} frames {self.info.format}>"

    @property
    def fps(self) -> float:
        return self.info.fps

    @property
    def timeline(self) -> str:
        """The clock `recorded_ns` is on; takes of older blobcap versions name no clock and are
        taken to share one (recorded together on one PC, the common case)."""
        return self.info.timeline or "monotonic:unknown"

    @property
    def recorded_ns(self) -> np.ndarray:
        """Each frame's instant on `timeline`: the host's clock when synced, else this PC's."""
        return self.t_host_ns if self.t_host_ns is not None else self.t_capture_ns

    @property
    def size(self) -> tuple[int, int]:
        return self.info.size

    def image(self, index: int) -> np.ndarray:
        """Frame `index` as H×W×3 BGR uint8 (format "png" only; use images() for any format)."""
        if self.info.format != "png":
            raise ValueError(f"take {self.path}: random access needs the png format; use images()")
        return _imread(self.path / FRAMES_DIR / frame_name(index), f"take {self.path}")

    def images(self) -> Iterator[np.ndarray]:
        """Every frame in order, H×W×3 BGR uint8. Stops early if a lossy video ends short."""
        if self.info.format == "png":
            for i in range(len(self)):
                yield self.image(i)
            return
        video = open_video(self.path / FRAMES_AVI, f"take {self.path}")
        try:
            for _ in range(len(self)):
                ok, image = video.read()
                if not ok or image is None:
                    return
                yield as_bgr(image)
        finally:
            video.release()

    def truth(self, index: int, labels: bool = True) -> Truth | None:
        """Ground truth of frame `index` (with its label image when kept and `labels`), None if
        not recorded."""
        if self._truth is None or index >= len(self._truth["t_s"]):
            return None
        record_i = {k: v[index] for k, v in self._truth.items()}
        return Truth.from_record(record_i, labels=self.labels(index) if labels else None)

    def labels(self, index: int) -> np.ndarray | None:
        """Frame `index`'s H×W uint8 part-label image, None if not recorded."""
        path = self.path / LABELS_DIR / frame_name(index)
        if not self.info.labels or not path.is_file():
            return None
        labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if labels is None:
            raise ConfigError(f"take {self.path}: cannot read {path.relative_to(self.path)}")
        return labels


def _imread(path: Path, what: str) -> np.ndarray:
    # Check first: cv2.imread only returns None, after printing a warning of its own.
    if not path.is_file():
        raise ConfigError(f"{what}: {path.name} is missing")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ConfigError(f"{what}: OpenCV cannot read {path.name} as an image")
    return as_bgr(image)


def open_video(path: Path, what: str) -> cv2.VideoCapture:
    """A video file opened with FFmpeg, or ConfigError naming it."""
    if not path.is_file():
        raise ConfigError(f"{what}: {path.name} is missing")
    video = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not video.isOpened():
        video.release()
        raise ConfigError(f"{what}: OpenCV (FFmpeg) cannot open {path.name} as a video")
    return video
