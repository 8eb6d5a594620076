# SPDX-License-Identifier: MIT
"""Replayed cameras: ``replay://PATH[?rate=realtime|max&loop=0|1&fps=NUM]``.

PATH (relative to the working directory, or absolute as ``replay:///abs/path``) is one of

* a take directory written by ``blobcap-edge record`` (see `hal.take`): frames, the recorded
  ``seq`` numbers (gaps included) and capture timestamps, and for sim:// takes the rig
  (``camera.rig``, ``camera.camera_index``) and ground truth (``frame.meta["truth"]`` and
  ``meta["t_s"]``, as sim:// gives them);
* a video file, read with FFmpeg; its frames' instants are index / frame rate;
* a folder of images (png, jpg, bmp, tif, ppm, webp), in natural name order (img2 before img10);
  instants index / fps.

Options:

* ``rate=realtime`` (default) delivers each frame at its instant on the shared timeline (below);
  a frame whose instant passed more than a frame period ago is skipped without being decoded,
  as a real camera drops frames when its reader falls behind (a seq gap, ``meta["lost"]``), so
  a source slower than real time stays on time instead of falling ever further behind.
  ``rate=max`` never sleeps and never skips: every frame, as fast as it decodes, stamped with
  its recorded instant (what offline processing, ``blobcap-host process``, needs).
* ``loop=1`` starts again at the end, seq and timestamps continuing upward; with ``loop=0``
  ``read()`` raises `EndOfStream` at the end.
* ``fps`` is used only when neither the take nor the file gives a frame rate (default 30).
* ``labels=0``: a sim take's ground truth without its label images (decoding them costs about
  a millisecond a frame that 2-D perception never uses; offline processing turns them off).

The shared timeline (``rate=realtime``). Frame instants are recorded instants moved onto the
live clock by an *anchor*: recorded instant ``rec`` plays at host instant ``host``, and every
frame keeps its recorded distance from it. The camera asks its `hal.clock.Timeline` for the
anchor of the take's clock (its ``timeline``: "monotonic:<clock id>" or "host:<clock id>" for
takes, "index" for videos and folders) at its first read. Given an edge's
`hal.clocksync.SyncClient`, the host answers, placing every take of one clock on one timeline
however far apart the edges start, and the instants are mapped onto this PC's clock through the
clock sync; with `hal.clock.LocalTimeline` (no host) the take's first frame plays now.

Delivered ``t_capture_ns`` is on this process's CLOCK_MONOTONIC (realtime), or the recorded
instant (max). The recorded stamp is in ``frame.meta["t_recorded_ns"]``; ``meta["index"]`` is
the frame's position in the source and ``meta["loop"]`` the pass. File timestamps
(CAP_PROP_POS_MSEC) are a media clock, not a capture clock, and unreliable before a read (hal.md
1.1), so they are never used.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal.calibration import Rig
from hal.camera import CameraBase, Frame
from hal.clock import Anchor, Clock, LocalTimeline, Timeline
from hal.errors import ConfigError, DeviceError, DeviceNotFound, EndOfStream
from hal.camera._convert import as_bgr
from hal.take import Take, is_take, open_video
from hal.url import DeviceURL, Opt, Scheme, build

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".pnm", ".webp"})


def _natural_key(name: str) -> list[Any]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


class _Entry:
    """One recorded frame: its seq and recorded instant, and how to decode it (only if it is used)."""

    __slots__ = ("seq", "t_rec_ns", "_load")

    def __init__(self, seq: int, t_rec_ns: int, load: Callable[[], tuple[np.ndarray, dict[str, Any]]]) -> None:
        self.seq = seq
        self.t_rec_ns = t_rec_ns
        self._load = load

    def load(self) -> tuple[np.ndarray, dict[str, Any]]:
        return self._load()


class _Sequential:
    """A video read in order, where skipping a frame only grabs it (no conversion)."""

    def __init__(self, path: Path, what: str) -> None:
        self.video = open_video(path, what)
        self.position = 0   # index of the next frame the video would give

    def image(self, index: int) -> np.ndarray | None:
        while self.position < index:
            if not self.video.grab():
                return None
            self.position += 1
        ok, image = self.video.read()
        self.position += 1
        return as_bgr(image) if ok and image is not None else None

    def release(self) -> None:
        self.video.release()


class _Source:
    """One pass over recorded frames: `entries()` yields an `_Entry` per frame, in order.

    timeline: the clock its recorded instants are on (the anchor's domain); first_ns: the first
    frame's recorded instant.
    """

    fps: float
    size: tuple[int, int]
    rig: Rig | None = None
    camera_index: int | None = None
    description: str = ""
    timeline: str = "index"
    first_ns: int = 0

    @property
    def period_ns(self) -> int:
        """One frame period, the gap a loop leaves between a pass's last frame and the next's first."""
        return round(1e9 / self.fps)

    def entries(self) -> Iterator[_Entry]:
        raise NotImplementedError


class _TakeSource(_Source):
    def __init__(self, path: Path, labels: bool = True) -> None:
        self.take = Take(path)
        self.labels = labels
        info = self.take.info
        self.size = info.size
        self.fps = info.fps
        self.rig = self.take.rig
        self.camera_index = info.camera_index
        self.timeline = self.take.timeline
        self.recorded = self.take.recorded_ns
        self.first_ns = int(self.recorded[0]) if len(self.recorded) else 0
        self.description = f"take of {len(self.take)} frames from {info.camera}"

    @property
    def period_ns(self) -> int:
        # The recorded rate, which may differ from the nominal one; per seq step, so that lost
        # frames do not lengthen it.
        dt = np.diff(self.recorded)
        dseq = np.diff(self.take.seq)
        ok = (dseq > 0) & (dt > 0)
        if ok.any():
            return int(np.median(dt[ok] / dseq[ok]))
        return round(1e9 / self.fps) if self.fps > 0 else round(1e9 / 30.0)

    def entries(self) -> Iterator[_Entry]:
        take = self.take
        video = _Sequential(take.path / "frames.avi", f"take {take.path}") if take.info.format != "png" else None

        def loader(i: int) -> Callable[[], tuple[np.ndarray, dict[str, Any]]]:
            def load() -> tuple[np.ndarray, dict[str, Any]]:
                image = take.image(i) if video is None else video.image(i)
                if image is None:
                    raise EndOfStream(f"take {take.path}: its video ends before frame {i}")
                meta: dict[str, Any] = {}
                truth = take.truth(i, labels=self.labels)
                if truth is not None:  # as the sim backend gives it
                    meta["truth"] = truth
                    meta["t_s"] = truth.t_s
                return image, meta
            return load

        try:
            for i in range(len(take)):
                yield _Entry(int(take.seq[i]), int(self.recorded[i]), loader(i))
        finally:
            if video is not None:
                video.release()


class _VideoSource(_Source):
    def __init__(self, path: Path, fps: float) -> None:
        self.path = path
        video = open_video(path, str(path))
        try:
            file_fps = video.get(cv2.CAP_PROP_FPS)
            self.size = (int(video.get(cv2.CAP_PROP_FRAME_WIDTH)), int(video.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            count = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            video.release()
        # Containers without a rate report 0, some report nonsense such as 90000 (the time base).
        self.fps = file_fps if 0 < file_fps <= 1000 else fps
        # The count is the container's estimate; the end is found by reading.
        self.count = count if count > 0 else None
        self.description = f"video {path.name}"

    def entries(self) -> Iterator[_Entry]:
        video = _Sequential(self.path, str(self.path))
        try:
            index = 0
            while self.count is None or index < self.count:
                if self.count is None or index == self.count - 1:
                    # Unknown or last: decode now, to learn whether the video really has it.
                    image = video.image(index)
                    if image is None:
                        return
                    yield _Entry(index, round(index * 1e9 / self.fps), lambda image=image: (image, {}))
                else:
                    def load(i: int = index) -> tuple[np.ndarray, dict[str, Any]]:
                        image = video.image(i)
                        if image is None:
                            raise EndOfStream(f"video {self.path.name} ends before frame {i}")
                        return image, {}
                    yield _Entry(index, round(index * 1e9 / self.fps), load)
                index += 1
        finally:
            video.release()


class _FolderSource(_Source):
    def __init__(self, path: Path, fps: float) -> None:
        self.files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                            key=lambda p: _natural_key(p.name))
        if not self.files:
            raise ConfigError(f"{path} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        first = self._read(self.files[0])
        self.size = (first.shape[1], first.shape[0])
        self.fps = fps
        self.description = f"{len(self.files)} images in {path.name or path}"

    @staticmethod
    def _read(path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ConfigError(f"OpenCV cannot read {path} as an image")
        return as_bgr(image)

    def entries(self) -> Iterator[_Entry]:
        for index, path in enumerate(self.files):
            def load(path: Path = path) -> tuple[np.ndarray, dict[str, Any]]:
                image = self._read(path)
                if (image.shape[1], image.shape[0]) != self.size:
                    raise ConfigError(f"{path} is {image.shape[1]}×{image.shape[0]}, the first image "
                                      f"{self.size[0]}×{self.size[1]}; images of one folder must share a size")
                return image, {}
            yield _Entry(index, round(index * 1e9 / self.fps), load)


class ReplayCamera(CameraBase):
    """A camera that plays back a take, a video file or an image folder (see the module docstring)."""

    SCHEME = Scheme(
        "replay", target="PATH", target_required=True,
        summary="a take recorded by blobcap-edge record, a video file or a folder of images",
        options={
            "rate": Opt(str, "realtime", "realtime paces by the timestamps; max never sleeps",
                        choices=("realtime", "max")),
            "loop": Opt(bool, False, "start again at the end"),
            "fps": Opt(float, 30.0, "frame rate when neither the take nor the file gives one", min=0.001),
            "labels": Opt(bool, True, "a sim take's ground truth with its label images"),
        },
    )

    TIMELINE = True   # open_camera hands it the edge's timeline

    def __init__(self, url: DeviceURL, clock: Clock, timeline: Timeline | None = None) -> None:
        self.url = url.text
        self.clock = clock
        self.timeline = timeline or LocalTimeline(clock)
        self.path = Path(url.target)
        self.realtime = url["rate"] == "realtime"
        self.paced = self.realtime
        self.loop = bool(url["loop"])
        self._source = self._open_source(url)
        self.size = self._source.size
        self.fps = float(self._source.fps)
        self.rig = self._source.rig
        self.camera_index = self._source.camera_index
        self._entries: Iterator[_Entry] | None = None
        self._closed = threading.Event()
        self._ended = False
        self._pass = 0
        self._anchor: Anchor | None = None
        self._t_base_ns = 0                # offset of this pass's first frame from the first pass's
        self._seq_base = 0
        self._first: tuple[int, int] | None = None  # (seq, t_recorded_ns) of the source's first frame
        self._last: tuple[int, int] | None = None
        self._index = 0
        self._period_ns = self._source.period_ns
        self.skipped = 0
        """Frames skipped because their instant had passed (this PC decoded slower than real time)."""

    def _open_source(self, url: DeviceURL) -> _Source:
        path = self.path
        if not path.exists():
            raise DeviceNotFound(f"{url.text}: no such take, video or image folder {str(path)!r}; "
                                 f"give a directory written by blobcap-edge record, a video file or an image folder")
        try:
            if path.is_dir():
                if is_take(path):
                    return _TakeSource(path, url["labels"])
                return _FolderSource(path, url["fps"])
            return _VideoSource(path, url["fps"])
        except ConfigError as exc:
            raise DeviceNotFound(f"{url.text}: {exc}") from exc
        except OSError as exc:
            raise DeviceNotFound(f"{url.text}: cannot read {str(path)!r} ({exc.strerror or exc})") from exc

    @classmethod
    def open(cls, url: DeviceURL, clock: Clock, timeline: Timeline | None = None) -> "ReplayCamera":
        return cls(url, clock, timeline)

    @classmethod
    def discover(cls) -> list[tuple[str, str]]:
        """Takes in the working directory (and the working directory itself, if it is one)."""
        found: list[tuple[str, str]] = []
        cwd = Path.cwd()
        try:
            children = sorted((p for p in cwd.iterdir() if p.is_dir()), key=lambda p: _natural_key(p.name))
        except OSError:
            children = []
        for path in [cwd, *children]:
            if not is_take(path):
                continue
            try:
                take = Take(path)
            except ConfigError as exc:
                logger.debug("skipping %s: %s", path, exc)
                continue
            target = "." if path == cwd else path.name
            w, h = take.size
            found.append((build("replay", target), f"take: {len(take)} frames {w}×{h} @ {take.fps:g} fps "
                                                   f"from {take.info.camera}"))
        return found

    @property
    def timeline_name(self) -> str:
        """The clock the source's instants are on: the domain its anchor is asked for."""
        return self._source.timeline

    def _next_entry(self) -> _Entry:
        while True:
            if self._entries is None:
                self._entries = self._source.entries()
            try:
                entry = next(self._entries)
            except StopIteration:
                self._entries = None
                if self._last is None:
                    raise EndOfStream(f"{self.url}: the source has no frames") from None
                if not self.loop:
                    self._ended = True
                    raise EndOfStream(f"{self.url}: end of the recording after {self._index} frames "
                                      f"(add loop=1 to replay it again)") from None
                self._next_pass()
                continue
            if self._first is None:
                self._first = (entry.seq, entry.t_rec_ns)
            self._last = (entry.seq, entry.t_rec_ns)
            return entry

    def read(self) -> Frame:
        if self._closed.is_set():
            raise DeviceError(f"{self.url}: read() after close()")
        if self._ended:
            raise EndOfStream(f"{self.url}: end of the recording after {self._index} frames")
        if self.realtime and self._anchor is None:
            self._anchor = self.timeline.anchor(self.timeline_name, self._source.first_ns, self._closed)
            if self._anchor is None:
                raise DeviceError(f"{self.url}: closed while waiting for the host's replay timeline")
        skipped = 0
        while True:
            try:
                entry = self._next_entry()
            except ConfigError as exc:
                raise DeviceError(f"{self.url}: {exc}") from exc
            t_rec_ns = self._t_base_ns + entry.t_rec_ns
            if not self.realtime:
                t_capture_ns = t_rec_ns
                break
            t_capture_ns = self.timeline.to_local(self._anchor.live_host_ns(t_rec_ns))
            if self.clock.now_ns() - t_capture_ns <= self._period_ns:
                break
            skipped += 1          # its instant has passed: a camera would have dropped it
            self.skipped += 1
            self._index += 1
        try:
            image, meta = entry.load()
        except ConfigError as exc:
            raise DeviceError(f"{self.url}: {exc}") from exc
        if self.realtime:
            self.clock.sleep_until(t_capture_ns, self._closed)
        meta.update(t_recorded_ns=entry.t_rec_ns, index=self._index, loop=self._pass)
        if skipped:
            meta["lost"] = skipped
        self._index += 1
        return Frame(image=image, seq=self._seq_base + entry.seq, t_capture_ns=t_capture_ns, meta=meta)

    def _next_pass(self) -> None:
        """Start the source again, after its last frame by one frame period; seq continues upward."""
        first_seq, first_t = self._first
        last_seq, last_t = self._last
        self._t_base_ns += (last_t - first_t) + self._period_ns
        self._seq_base += (last_seq - first_seq) + 1
        self._pass += 1
        self._index = 0

    def close(self) -> None:
        self._closed.set()   # also ends a wait for the timeline
        if self._entries is not None:
            self._entries.close()  # releases an open VideoCapture now, not at garbage collection
            self._entries = None
        if self.skipped:
            logger.warning("%s: %d frames skipped: their instant had passed before they could be decoded (this PC "
                           "is slower than real time for this source; use rate=max or blobcap-host process to "
                           "use every frame)", self.url, self.skipped)
