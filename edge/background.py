# SPDX-License-Identifier: MIT
"""Background model and subtraction (paper section 3.1: "a background image per camera and the
thresholds of background subtraction" are prepared in advance; section 3.2 step 1).

Contract.

* `build_background(images)` takes K ≥ 2 frames of the empty scene (H×W×3 BGR uint8, the
  CAPTURE resolution, e.g. 640×480) and keeps, per pixel and channel, the temporal mean and
  standard deviation (the spread). Both are H×W×3 float32 BGR.
* `save_background` / `load_background` write and read a ``.npz`` holding ``kind``
  (``"blobcap-background"``), ``version`` (1), ``width``, ``height``, ``frames``, ``camera`` and the
  two arrays. The model stays at the capture resolution, so one file serves any processing size
  (`BackgroundModel.resized`). Every problem while loading is one `ConfigError` naming the file.
* `thresholds(model, k_sigma, floor_dn)` gives the per-pixel, per-channel threshold image and
  `foreground(image, mean, threshold)` the H×W uint8 mask (255 = foreground).

The rules, and why.

* Colour distance: the per-channel absolute difference, and a pixel is foreground when ANY
  channel departs by more than that channel's threshold (an L∞ test with a per-channel scale).
  With uint8 images this is ``absdiff`` and ``compare`` in OpenCV (and a grey conversion to OR
  the three channels' results): no floating point per frame.
* Threshold per pixel and channel: ``max(k_sigma · σ, floor_dn)``, rounded up to an integer DN
  (the tracker's defaults: k = 4, floor = 12 DN; `edge.blobs.TrackerConfig`).
  k·σ adapts to the noisy pixels (edges of the room's texture blur differently, flickering
  lights raise σ everywhere when they were on while the background was captured); the floor
  keeps a model built from a noise-free or very short sequence from declaring the whole image
  foreground at the slightest change, and covers what K frames cannot estimate (σ of 2 DN is
  estimated from 30 frames to ±13 %).
* Resizing (`BackgroundModel.resized`): the mean is resized with INTER_AREA like the live frames
  (the ICM's resize), so the two stay comparable bit for bit up to rounding; the spread is
  resized with INTER_AREA too, which *overestimates* the noise of an area-averaged pixel (a
  2×2 average of independent noise has σ/2): conservative on purpose, thresholds err towards
  background, and the floor dominates anyway at the default k.
* Speckle: what survives the threshold through sensor noise is isolated pixels; an opening with a
  small square kernel (`clean_px`, 3 at 320×240) removes them. The clean mask is what the subject's
  bounding rectangle is taken from; the colour classification uses the raw mask (an opening
  would also eat a wrist or a finger, which the colour test already guards).

`bounding_rect(mask, clean_px, margin_px)` is computed from an *erosion* only: the bounding
rectangle of an opening equals that of the erosion grown by the kernel's half-width (for a
square kernel), which saves one full-frame pass per frame.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hal.errors import ConfigError

KIND = "blobcap-background"
VERSION = 1

__all__ = ["BackgroundModel", "Occupied", "build_background", "build_background_occupied", "changing", "box_of",
           "capture_warnings",
           "save_background", "load_background", "thresholds", "foreground", "clean", "bounding_rect", "KIND",
           "VERSION"]


@dataclass(frozen=True, eq=False)
class BackgroundModel:
    """The empty scene as one camera sees it.

    mean: H×W×3 float32 BGR, the per-pixel temporal mean (DN). spread: H×W×3 float32 BGR, the
    per-pixel, per-channel temporal standard deviation (DN). frames: how many frames it was built
    from. camera: the URL it was captured from (informational). unseen: H×W bool, the pixels
    never seen empty (`build_background_occupied`), where every pixel counts as foreground and
    only the colour classes decide; None: all were seen.
    """

    mean: np.ndarray
    spread: np.ndarray
    frames: int
    camera: str = ""
    unseen: np.ndarray | None = None

    def __post_init__(self) -> None:
        m, s = self.mean, self.spread
        if m.ndim != 3 or m.shape[2] != 3 or m.shape[0] < 1 or m.shape[1] < 1:
            raise ValueError(f"background mean must be H×W×3, not {m.shape}")
        if s.shape != m.shape:
            raise ValueError(f"background spread {s.shape} must have the mean's shape {m.shape}")
        if m.dtype != np.float32 or s.dtype != np.float32:
            raise ValueError("background mean and spread must be float32")
        if self.frames < 1:
            raise ValueError(f"background frames must be >= 1, not {self.frames}")
        if self.unseen is not None and (self.unseen.shape != m.shape[:2] or self.unseen.dtype != bool):
            raise ValueError(f"background unseen mask must be H×W bool {m.shape[:2]}, not {self.unseen.shape} "
                             f"{self.unseen.dtype}")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px."""
        return int(self.mean.shape[1]), int(self.mean.shape[0])

    def resized(self, width: int, height: int) -> "BackgroundModel":
        """The model at another resolution (INTER_AREA, as the ICM resizes frames; see the module
        docstring for why the spread is resized the same way)."""
        if (width, height) == self.size:
            return self
        if width < 1 or height < 1:
            raise ValueError(f"cannot resize a background model to {width}×{height}")
        size = (int(width), int(height))
        mean = cv2.resize(self.mean, size, interpolation=cv2.INTER_AREA)
        spread = cv2.resize(self.spread, size, interpolation=cv2.INTER_AREA)
        unseen = None
        if self.unseen is not None:     # a pixel partly over an unseen one is unseen: err towards foreground
            unseen = cv2.resize(self.unseen.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0
        return BackgroundModel(mean.astype(np.float32), spread.astype(np.float32), self.frames, self.camera, unseen)

    def mean_u8(self) -> np.ndarray:
        """H×W×3 uint8 BGR: the mean rounded, what live frames are compared with."""
        return np.clip(np.rint(self.mean), 0, 255).astype(np.uint8)


def build_background(images: Iterable[np.ndarray], camera: str = "") -> BackgroundModel:
    """The model of K ≥ 2 frames of the empty scene (each H×W×3 BGR uint8, all the same size).

    Mean and (population) standard deviation per pixel and channel, accumulated in float64 so any K
    is exact enough; frames are streamed, not stacked.
    """
    total = total_sq = None
    k = 0
    shape = None
    for image in images:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"background frames must be H×W×3 uint8 BGR, frame {k} is {image.shape} {image.dtype}")
        if shape is None:
            shape = image.shape
            total = np.zeros(shape, dtype=np.float64)
            total_sq = np.zeros(shape, dtype=np.float64)
        elif image.shape != shape:
            raise ValueError(f"background frame {k} is {image.shape}, frame 0 was {shape}")
        f = image.astype(np.float64)
        total += f
        total_sq += f * f
        k += 1
    if k < 2:
        raise ValueError(f"a background model needs at least 2 frames of the empty scene, got {k}")
    mean = total / k
    var = np.maximum(total_sq / k - mean * mean, 0.0)
    return BackgroundModel(mean.astype(np.float32), np.sqrt(var).astype(np.float32), k, camera)


def changing(model: BackgroundModel, spread_dn: float = 10.0) -> np.ndarray:
    """H×W bool: pixels whose spread over the capture exceeded `spread_dn` in some channel. A
    camera's noise is 1–3 DN; someone moving through the scene leaves tens of DN: a scene that
    was not empty while `build_background` averaged it."""
    return (model.spread > np.float32(spread_dn)).any(axis=2)


def box_of(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) px around the set pixels of an H×W mask; None when none is set."""
    x, y, w, h = cv2.boundingRect(np.asarray(mask).astype(np.uint8))
    return (x, y, w, h) if w and h else None


@dataclass(frozen=True, eq=False)
class Occupied:
    """`build_background_occupied`'s result. model: the background (its ``unseen`` set).
    doubtful: H×W bool, pixels near where the performer was whose modelled background has a
    colour `looks_like_performer` accepts (a body part that stood still there more than half the
    time looks like background): the model is kept, and the caller warns. None: not checked."""

    model: BackgroundModel
    doubtful: np.ndarray | None


def build_background_occupied(images: Iterable[np.ndarray], camera: str = "", *, moved_dn: float = 25.0,
                              grow_px: int = 7, min_free: int = 3, min_region: float = 0.002,
                              looks_like_performer: Callable[[np.ndarray], np.ndarray] | None = None,
                              near_px: int = 15) -> Occupied:
    """The empty scene from frames with the performer in them (each H×W×3 BGR uint8), where and
    as far as the performer moved: a pixel is modelled from the frames in which it showed the
    background.

    1. Per pixel and channel, the median over all frames: what the pixel shows most of the time,
       the background wherever the performer covered it less than half the time.
    2. In each frame, a pixel departing from that median by more than `moved_dn` in any channel
       is the performer (or their shadow), and so is everything within `grow_px` of it (a body's
       edges blend into the background and stay near the median).
    3. A part of the performer that stays put more than half the time (the legs while the arms
       move) is its own median: it never departs from it and would pass for background. Such a
       part sits within the region the moving parts sweep, so pixels inside the swept regions
       (of at least `min_region` of the image: specks of noise are not a body), their holes
       filled and closed by a disc of 1/20 of the image height, that were never marked in step 2
       are not trusted either.
    4. Per pixel, the mean and spread over the frames where it was not marked, when there are at
       least `min_free` of them and it is trusted; the rest is ``unseen``: modelled by the median
       and treated as foreground always, where the colour classes alone decide.
    5. With `looks_like_performer` (H×W×3 uint8 image -> H×W bool, e.g. "a tracked colour class
       takes it"), the trusted pixels within `near_px` of those regions whose modelled colour it
       accepts are ``doubtful``: on the simulator these hold 93–100 % of the
       pixels where a still body part leaked into the model, and 0.2–3.7 % of the trusted ones.

    Frames are held in memory (K×H×W×3 bytes: give a few dozen spread over the take, not
    every frame)."""
    frames = [np.asarray(f) for f in images]
    if len(frames) < 2 * min_free:
        raise ValueError(f"a background from an occupied scene needs at least {2 * min_free} frames spread over the "
                         f"performer's moves, got {len(frames)}")
    shape = frames[0].shape
    for k, f in enumerate(frames):
        if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
            raise ValueError(f"background frames must be H×W×3 uint8 BGR, frame {k} is {f.shape} {f.dtype}")
        if f.shape != shape:
            raise ValueError(f"background frame {k} is {f.shape}, frame 0 was {shape}")
    stack = np.stack(frames)                                            # K×H×W×3
    median = np.median(stack, axis=0).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1))
    # |f − median| > moved_dn in any channel ⇔ > floor(moved_dn): the differences are whole DN.
    over_dn = np.full(shape, min(255, int(np.floor(moved_dn))), np.uint8)
    moved = np.empty(stack.shape[:3], bool)
    for k, f in enumerate(stack):
        moved[k] = cv2.dilate(foreground(f, median, over_dn), kernel) > 0
    swept = moved.any(axis=0).astype(np.uint8)
    hulls = np.zeros(shape[:2], np.uint8)
    contours, _ = cv2.findContours(swept, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    # Only regions a body could sweep: a video's compression shimmer and a flickering edge leave
    # thin scattered specks, whose hulls would cover the room with triangles.
    contours = [c for c in contours if cv2.contourArea(c) >= min_region * shape[0] * shape[1]]
    # The swept regions with their holes filled, closed by a disc of 1/20 of the image's height:
    # it bridges the gap between two moving arms over a still torso, and unlike a convex hull it
    # does not fill the room between a swept arm and a swept foot.
    cv2.drawContours(hulls, contours, -1, 1, thickness=cv2.FILLED)
    r = max(3, shape[0] // 40)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    hulls = cv2.morphologyEx(hulls, cv2.MORPH_CLOSE, disc)
    filled, _ = cv2.findContours(hulls, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(hulls, filled, -1, 1, thickness=cv2.FILLED)
    never_moved_inside = (hulls > 0) & (swept == 0)
    free = ~moved                                                       # K×H×W
    n_free = free.sum(axis=0)
    unseen = (n_free < min_free) | never_moved_inside
    # Summed a frame at a time under its mask: exact in float64, and without the K×H×W×3
    # float64 copies (1.7 GB for 34 portrait 1088×1920 frames) a whole-stack product makes.
    total = np.zeros(shape, np.float64)
    total_sq = np.zeros(shape, np.float64)
    for f, fr in zip(stack, free):
        mask = fr.view(np.uint8)
        cv2.accumulate(f, total, mask)
        cv2.accumulateSquare(f, total_sq, mask)
    n = np.maximum(n_free, 1)[..., None].astype(np.float64)
    mean = total / n
    spread = np.sqrt(np.maximum(total_sq / n - mean * mean, 0.0))
    mean[unseen] = median[unseen]
    spread[unseen] = 0.0
    model = BackgroundModel(mean.astype(np.float32), spread.astype(np.float32), len(frames), camera,
                            unseen if unseen.any() else None)
    doubtful = None
    if looks_like_performer is not None:
        region = np.zeros(shape[:2], np.uint8)
        region = cv2.dilate(hulls, np.ones((2 * near_px + 1, 2 * near_px + 1), np.uint8))
        doubtful = (region > 0) & ~unseen & np.asarray(looks_like_performer(model.mean_u8()), bool)
    return Occupied(model, doubtful)


def thresholds(model: BackgroundModel, k_sigma: float, floor_dn: float) -> np.ndarray:
    """H×W×3 uint8: per pixel and channel, ceil(max(k_sigma · spread, floor_dn)), at most 255.

    A channel is foreground when |pixel − mean| is strictly greater than this.
    """
    thr = np.maximum(model.spread * np.float32(k_sigma), np.float32(floor_dn))
    return np.clip(np.ceil(thr), 0, 255).astype(np.uint8)


def foreground(image: np.ndarray, mean_u8: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """H×W uint8 mask, 255 where any channel of `image` departs from `mean_u8` by more than
    `threshold` (all H×W×3 uint8 of one size; views into larger images are fine)."""
    diff = cv2.absdiff(image, mean_u8)
    over = cv2.compare(diff, threshold, cv2.CMP_GT)          # H×W×3, 255 per channel over
    # Any channel set, in one pass: a grey conversion weighs each channel by at least 0.114, so
    # a single 255 channel still gives a grey level >= 29 and three zeros give 0 (numpy's
    # reductions over the channel axis are ~50 times slower at this size).
    gray = cv2.cvtColor(over, cv2.COLOR_BGR2GRAY)
    return cv2.compare(gray, 0, cv2.CMP_GT)


def clean(mask: np.ndarray, clean_px: int) -> np.ndarray:
    """The mask after an opening with a clean_px × clean_px square (speckle removed)."""
    if clean_px <= 1:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (clean_px, clean_px))
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)


def bounding_rect(mask: np.ndarray, clean_px: int, margin_px: int = 0) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) of the clean foreground (see the module docstring), grown by `margin_px` on
    every side and clipped to the image; None when nothing is foreground."""
    h_img, w_img = mask.shape[:2]
    if clean_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (clean_px, clean_px))
        core = cv2.erode(mask, kernel)
        grow = clean_px // 2 + margin_px
    else:
        core, grow = mask, margin_px
    x, y, w, h = cv2.boundingRect(core)
    if w == 0 or h == 0:
        return None
    x0, y0 = max(0, x - grow), max(0, y - grow)
    x1, y1 = min(w_img, x + w + grow), min(h_img, y + h + grow)
    return x0, y0, x1 - x0, y1 - y0


# -- files -----------------------------------------------------------------------------------


def capture_warnings(model: BackgroundModel, doubtful: np.ndarray | None = None, *, occupied: bool = False
                     ) -> list[str]:
    """What a user must know of a captured background, one line each (without "warning: "):
    for an occupied capture, what was never seen empty and what may be a still body part
    (`doubtful`); for a plain one, that the scene changed while it was averaged."""
    out = []
    if occupied:
        if model.unseen is not None:
            x, y, bw, bh = box_of(model.unseen)
            out.append(f"{model.unseen.mean():.1%} of the image was never seen empty (within x {x}..{x + bw}, "
                       f"y {y}..{y + bh} px): there every pixel is foreground and only the colour classes decide; "
                       f"capture again with the performer elsewhere to model it")
        if doubtful is not None and doubtful.any():
            x, y, bw, bh = box_of(doubtful)
            out.append(f"{doubtful.mean():.1%} of the image near the performer has the colour of one of its classes "
                       f"in the background model (within x {x}..{x + bw}, y {y}..{y + bh} px): a body part that "
                       f"stood still there more than half the time; the performer is not seen there")
    else:
        moving = changing(model)
        if moving.mean() > 0.002:
            x, y, bw, bh = box_of(moving)
            out.append(f"the scene changed while it was captured ({moving.mean():.1%} of the image, within "
                       f"x {x}..{x + bw}, y {y}..{y + bh} px, varied by more than 10 DN): someone or something moved "
                       f"in view and is averaged into the model; capture the empty scene, or use --occupied")
    return out


def save_background(model: BackgroundModel, path: str | os.PathLike) -> None:
    """Write `model` to `path` (.npz, compressed), atomically: a crash leaves the old file."""
    path = Path(path)
    w, h = model.size
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, kind=np.array(KIND), version=np.int64(VERSION), width=np.int64(w),
                                height=np.int64(h), frames=np.int64(model.frames), camera=np.array(model.camera),
                                mean=model.mean, spread=model.spread,
                                **({"unseen": model.unseen} if model.unseen is not None else {}))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def load_background(path: str | os.PathLike) -> BackgroundModel:
    """Read a model written by `save_background`. Raises ConfigError naming the file when it is
    missing, unreadable, not a background model, of another version, or inconsistent."""
    p = Path(path)
    what = f"background file {p}"
    try:
        npz = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise ConfigError(f"{what}: not found; build one from frames of the empty scene first") from None
    except IsADirectoryError:
        raise ConfigError(f"{what}: is a directory, not a background model (.npz)") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as exc:
        raise ConfigError(f"{what}: not a readable .npz file ({_short(exc)}); rebuild it from the empty scene") from None
    try:
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ConfigError(f"{what}: holds a bare array, not a background model; rebuild it")
        with npz:
            names = set(npz.files)
            if "kind" not in names or str(npz["kind"]) != KIND:
                raise ConfigError(f"{what}: not a blobcap background model (no kind = {KIND!r})")
            version = int(npz["version"]) if "version" in names else -1
            if version != VERSION:
                raise ConfigError(f"{what}: background model version {version}, this blobcap reads version "
                                  f"{VERSION}; rebuild it from the empty scene")
            missing = {"width", "height", "frames", "camera", "mean", "spread"} - names
            if missing:
                raise ConfigError(f"{what}: missing {', '.join(sorted(missing))}; rebuild it")
            w, h, frames = int(npz["width"]), int(npz["height"]), int(npz["frames"])
            mean, spread = npz["mean"], npz["spread"]
            camera = str(npz["camera"])
            unseen = npz["unseen"] if "unseen" in names else None
    except ConfigError:
        raise
    # What a cut or flipped zip raises when a member is read: zipfile's CRC check, zlib's inflate,
    # numpy's .npy header parser; TypeError/ValueError/OverflowError: int() of an array that is
    # not one finite number.
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError,
            TypeError, OverflowError) as exc:
        raise ConfigError(f"{what}: corrupt ({_short(exc)}); rebuild it from the empty scene") from None
    if mean.shape != (h, w, 3) or spread.shape != (h, w, 3):
        raise ConfigError(f"{what}: arrays {mean.shape} / {spread.shape} do not match its size {w}×{h}")
    if mean.dtype != np.float32 or spread.dtype != np.float32:
        raise ConfigError(f"{what}: arrays are {mean.dtype} / {spread.dtype}, not float32")
    if not (np.isfinite(mean).all() and np.isfinite(spread).all()) or frames < 1:
        raise ConfigError(f"{what}: holds non-finite values or no frames; rebuild it")
    if unseen is not None and (unseen.shape != (h, w) or unseen.dtype != bool):
        raise ConfigError(f"{what}: its unseen mask {unseen.shape} {unseen.dtype} is not {h}×{w} bool; rebuild it")
    return BackgroundModel(mean, spread, frames, camera, unseen)


def _short(exc: BaseException) -> str:
    """An exception's message on one line, not too long."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 120 else text[:117] + "..."
