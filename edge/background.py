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
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hal.errors import ConfigError

KIND = "blobcap-background"
VERSION = 1

__all__ = ["BackgroundModel", "build_background", "save_background", "load_background", "thresholds",
           "foreground", "clean", "bounding_rect", "KIND", "VERSION"]


@dataclass(frozen=True, eq=False)
class BackgroundModel:
    """The empty scene as one camera sees it.

    mean: H×W×3 float32 BGR, the per-pixel temporal mean (DN). spread: H×W×3 float32 BGR, the
    per-pixel, per-channel temporal standard deviation (DN). frames: how many frames it was built
    from. camera: the URL it was captured from (informational).
    """

    mean: np.ndarray
    spread: np.ndarray
    frames: int
    camera: str = ""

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
        return BackgroundModel(mean.astype(np.float32), spread.astype(np.float32), self.frames, self.camera)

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


def save_background(model: BackgroundModel, path: str | os.PathLike) -> None:
    """Write `model` to `path` (.npz, compressed), atomically: a crash leaves the old file."""
    path = Path(path)
    w, h = model.size
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, kind=np.array(KIND), version=np.int64(VERSION), width=np.int64(w),
                                height=np.int64(h), frames=np.int64(model.frames), camera=np.array(model.camera),
                                mean=model.mean, spread=model.spread)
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
    return BackgroundModel(mean, spread, frames, camera)


def _short(exc: BaseException) -> str:
    """An exception's message on one line, not too long."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 120 else text[:117] + "..."
