# SPDX-License-Identifier: MIT
"""Colour model of the paper (eq. 1–3): fit, classify, lookup table, TOML file.

Model (eq. 1). For a pixel (r, g, b) the brightness is i = (r + g + b) / 3, and a colour class is
a curve through the origin parameterised by brightness::

    r̂(i) = R2·i² + R1·i      ĝ(i) = G2·i² + G1·i      b̂(i) = B2·i² + B1·i

Pixels are BGR in OpenCV; everything here converts at the boundary, the formulas and the file
keep the paper's r, g, b order: ``coeffs = ((R2, G2, B2), (R1, G1, B1))``.

Learning (eq. 2). With the m training pixels of a class, the six parameters solve by linear
least squares ``[r g b] (m×3) = [i² i] (m×2) · coeffs (2×3)``.

Classification (eq. 3). error = (r − r̂)² + (g − ĝ)² + (b − b̂)², in DN². The pixel belongs to the
class when error < threshold. When several classes accept it, it takes the one with the smallest
error relative to its threshold (error / threshold), so a tight class is not swamped by a loose
one. ``0`` means no class; class k is ``model.classes[k − 1]``.

Rules chosen here (the paper leaves them open):

* Threshold: ``THRESHOLD_MARGIN`` (2.0) × the ``THRESHOLD_PERCENTILE`` (99th) percentile of the
  class's own training errors. A high percentile instead of the maximum, because training
  patches cut by hand (or from label images) hold a few mixed or mislabelled pixels; the margin,
  because live pixels are seen at another resolution and noise (an area-averaged 320×240 pixel)
  than the training pixels.
* Brightness range: every curve passes through the origin, so near black all classes meet and
  eq. 3 alone would call any dark pixel (shadows, dark trousers, hair) a member of every class.
  A class therefore only accepts pixels with i in [i_min, i_max], the 0.5th to 99.5th percentile
  of its training brightness widened by ``I_MARGIN`` (15 %, and 4 DN). This is an addition to
  the paper, stored in the file beside the six parameters; a file without it accepts 0–255.
* Curvature from a patch of one brightness: the i² terms are fitted only when the training
  brightness spans at least as far as the range above reaches beyond it on either side. A patch
  of nearly one brightness (a rectangle inside a uniformly lit cap) determines the colour but not
  how it bends with brightness: its i² terms fit the patch's noise and, extrapolated, turn into
  errors of hundreds of DN² a few DN outside it (the Pose2Sim demo's cam03 cap, trained over
  70–76 DN: the curve's r/i ran from 0.39 to 0.78 over 64–108 DN, the cap's own stayed at
  0.43–0.49, and as the performer leant away and the cap caught the light 85–89 % of it went
  unclassified: the head blob drifted up to 36 px, on the few pixels left). Such a class is the
  straight curve (R2 = G2 = B2 = 0: one chromaticity, as shading gives a matte surface), fitted
  by the same least squares, and as that holds across shading its brightest accepted pixel is
  where its brightest channel saturates (255 DN), not the patch's 99.5th percentile + 15 %;
  i_min stays (the curves still meet near black). The simulator's classes, trained over a body
  part's shading (spans of 1.5–2.9×), keep the paper's curve.
* Classes must not swallow each other: `learn` classifies every class's training pixels with
  the model and, while a class A takes more than ``MAX_STOLEN`` (0.5 %) of another class B's,
  tightens A, one step at a time. As the curves meet near black, the overlap is usually with a
  darker class: if the stolen pixels are darker than most of A's own and raising A's i_min to
  just above them (their 99.5th percentile of brightness) keeps ``MIN_KEPT`` (90 %) of A's own
  pixels, that is done; otherwise A's threshold is lowered by 20 %, never below its own
  ``MIN_PERCENTILE`` (90th) error. What overlap remains at those floors is a true ambiguity of
  the colours (on the simulator: dark grey trousers catching the warm key light against skin in
  the cool fill light's shade, up to 10 % of either's pixels in the side views; shirt and socks
  separate from everything); the tracker resolves it in space (`edge.blobs`).
* The background is kept out by the background subtraction (`edge.background`), not by the
  colour model: the tracker classifies only foreground pixels.

Lookup table. `ColourLUT` holds eq. 3 evaluated for every colour of a quantised RGB cube;
classifying is then one table look-up per pixel. With ``bits = 8`` (the default) the table has
2²⁴ entries (16 MiB) and is *exact*: it gives the direct formula's class for every possible
pixel. Fewer bits (a smaller table) evaluate each cell at its centre colour, so pixels within
half a cell of a class boundary can differ from the direct formula; `lut_disagreement` measures
that (on simulator frames: 0.6–2 % of the pixels at 7 bits, 1.2–4.3 % at 6 bits, 0 at 8 bits).
The exact table is built from the formula over the colours some class can accept (a few per
cent of the cube: `_exact_table`), in 0.1–0.5 s.

File (TOML, written with `hal.tomlw`)::

    kind = "blobcap-colours"
    version = 1
    [classes.skin]                  # one table per class, in class order
    coeffs = [[R2, G2, B2], [R1, G1, B1]]
    threshold = 123.4               # DN²
    i_min = 40.0                    # optional, default 0
    i_max = 250.0                   # optional, default 255
    blobs = ["head"]                # optional: the blobs it makes (head, hands, feet, torso);
                                    # default by name: skin head and hands, sock feet, shirt torso
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal import tomlw
from hal.config import from_table
from hal.errors import ConfigError

KIND = "blobcap-colours"
VERSION = 1

THRESHOLD_PERCENTILE = 99.0
THRESHOLD_MARGIN = 2.0
MIN_PERCENTILE = 90.0
MAX_STOLEN = 0.005
MIN_KEPT = 0.9
I_PERCENTILES = (0.5, 99.5)
I_MARGIN = 0.15
I_MARGIN_DN = 4.0

# The blobs a class's pixels can make, and what each class makes unless it says (ColourClass.blobs).
ROLES = ("head", "hands", "feet", "torso")
DEFAULT_ROLES: dict[str, tuple[str, ...]] = {"skin": ("head", "hands"), "sock": ("feet",), "shirt": ("torso",)}

# Which simulator parts train which class (hal.sim.truth.PART_NAMES). The shirt is long-sleeved:
# torso and arms share its colour.
CLASS_PARTS: dict[str, tuple[str, ...]] = {
    "skin": ("head", "left_hand", "right_hand"),
    "sock": ("left_foot", "right_foot"),
    "shirt": ("torso", "left_upper_arm", "left_forearm", "right_upper_arm", "right_forearm"),
    "trousers": ("pelvis", "left_thigh", "left_shin", "right_thigh", "right_shin"),
}
# The same in a cap (sim:// cap=on): the head is a class of its own.
CAP_CLASS_PARTS: dict[str, tuple[str, ...]] = {"cap": ("head",), "skin": ("left_hand", "right_hand"),
                                               **{k: v for k, v in CLASS_PARTS.items() if k != "skin"}}

__all__ = ["ROLES", "DEFAULT_ROLES", "ColourClass", "ColourModel", "ColourLUT", "ClassReport", "report_lines", "fit_class", "learn", "classify", "class_errors",
           "diagnose", "two_colours",
           "save_colours", "load_colours", "region_pixels", "point_pixels", "label_samples", "take_samples", "take_parts", "take_blobs",
           "lut_disagreement", "CLASS_PARTS", "CAP_CLASS_PARTS"]


@dataclass(frozen=True)
class ColourClass:
    """One colour class of eq. 1.

    coeffs: ((R2, G2, B2), (R1, G1, B1)), the paper's order (r, g, b), DN per DN² and per DN.
    threshold: eq. 3's error bound, DN². i_min, i_max: accepted brightness range, DN. blobs: the
    blobs this class's pixels make (`ROLES`), () = by its name (`DEFAULT_ROLES`: skin the head
    and hands, sock the feet, shirt the torso; other names none: they compete in eq. 3 only).
    """

    name: str
    coeffs: tuple[tuple[float, float, float], tuple[float, float, float]]
    threshold: float
    i_min: float = 0.0
    i_max: float = 255.0
    blobs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError("colour class name must be a non-empty string")
        try:
            c = np.asarray(self.coeffs, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"colour class {self.name}: coeffs must be 2×3 numbers") from None
        if c.shape != (2, 3) or not np.isfinite(c).all():
            raise ValueError(f"colour class {self.name}: coeffs must be 2×3 finite numbers ((R2, G2, B2), (R1, G1, B1))")
        object.__setattr__(self, "coeffs", tuple(tuple(float(v) for v in row) for row in c))
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"colour class {self.name}: threshold must be a positive number of DN², not {self.threshold}")
        if not (0.0 <= self.i_min < self.i_max):
            raise ValueError(f"colour class {self.name}: brightness range i_min={self.i_min}, i_max={self.i_max} "
                             "must satisfy 0 <= i_min < i_max")
        object.__setattr__(self, "blobs", tuple(self.blobs))
        bad = [b for b in self.blobs if b not in ROLES]
        if bad:
            raise ValueError(f"colour class {self.name}: blobs {bad} are not among {', '.join(ROLES)}")
        if len(self.blobs) > 1 and set(self.blobs) != {"head", "hands"}:
            raise ValueError(f"colour class {self.name}: blobs {list(self.blobs)}: a class makes one of "
                             f"{', '.join(ROLES)}, or the head and hands together (as skin does)")

    @property
    def roles(self) -> tuple[str, ...]:
        """The blobs it makes: `blobs`, or by its name."""
        return self.blobs or DEFAULT_ROLES.get(self.name, ())


@dataclass(frozen=True, eq=False)
class ColourModel:
    """The colour classes of one set-up (names unique); label k means classes[k − 1]."""

    classes: tuple[ColourClass, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "classes", tuple(self.classes))
        if not 1 <= len(self.classes) <= 254:
            raise ValueError(f"a colour model needs 1 to 254 classes, not {len(self.classes)}")
        names = [c.name for c in self.classes]
        if len(set(names)) != len(names):
            raise ValueError(f"colour class names must be unique: {names}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.classes)

    def roles(self) -> dict[str, tuple[int, ...]]:
        """Blob role -> the labels (1-based) of the classes that make it. A role some class names
        in its `blobs` is made by those only: a "cap" class with blobs = ["head"] takes the head
        from skin, which then makes the hands alone."""
        explicit = {r for c in self.classes for r in c.blobs}
        out: dict[str, list[int]] = {r: [] for r in ROLES}
        for k, c in enumerate(self.classes):
            for r in c.roles:
                if c.blobs or r not in explicit:
                    out[r].append(k + 1)
        return {r: tuple(v) for r, v in out.items()}

    def index(self, name: str) -> int:
        """The label of class `name` (1-based, as in `classify`'s output)."""
        for k, c in enumerate(self.classes):
            if c.name == name:
                return k + 1
        raise KeyError(f"no colour class {name!r}; the model has {', '.join(self.names)}")

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per class, BGR order: c2 K×3, c1 K×3, 1/threshold K, i_min K, i_max K (float32)."""
        c = np.array([cl.coeffs for cl in self.classes], dtype=np.float64)   # K×2×3 (r, g, b)
        c2 = c[:, 0, ::-1].astype(np.float32)
        c1 = c[:, 1, ::-1].astype(np.float32)
        inv = np.array([1.0 / cl.threshold for cl in self.classes], dtype=np.float32)
        lo = np.array([cl.i_min for cl in self.classes], dtype=np.float32)
        hi = np.array([cl.i_max for cl in self.classes], dtype=np.float32)
        return c2, c1, inv, lo, hi

    def lut(self, bits: int = 8) -> "ColourLUT":
        """The lookup table of this model (built once per model and bit depth, then reused)."""
        cache = self.__dict__.setdefault("_luts", {})
        if bits not in cache:
            cache[bits] = ColourLUT.build(self, bits)
        return cache[bits]


# -- eq. 2: learning -------------------------------------------------------------------------


def _as_pixels(pixels_bgr: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(pixels_bgr)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{what}: training pixels must be N×3 BGR, not {p.shape}")
    return p


def class_errors(coeffs: np.ndarray, pixels_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(error N, brightness N) of N×3 BGR pixels against a 2×3 (r, g, b) coefficient array (eq. 3)."""
    p = pixels_bgr.astype(np.float64)
    i = p.sum(axis=1) / 3.0
    c = np.asarray(coeffs, dtype=np.float64)
    model = (i * i)[:, None] * c[0][::-1] + i[:, None] * c[1][::-1]
    return ((p - model) ** 2).sum(axis=1), i


def fit_class(name: str, pixels_bgr: np.ndarray, *, percentile: float = THRESHOLD_PERCENTILE,
              margin: float = THRESHOLD_MARGIN) -> ColourClass:
    """Fit one class to N×3 BGR uint8 training pixels (eq. 2) and set its threshold and
    brightness range from the training distribution (module docstring)."""
    p = _as_pixels(pixels_bgr, f"colour class {name}")
    if len(p) < 10:
        raise ValueError(f"colour class {name}: {len(p)} training pixels, need at least 10")
    pf = p.astype(np.float64)
    i = pf.sum(axis=1) / 3.0
    A = np.column_stack([i * i, i])
    rgb = pf[:, ::-1]
    if np.linalg.matrix_rank(A) < 2:
        raise ValueError(f"colour class {name}: training pixels all have one brightness; "
                         "give a patch with some shading")
    lo, hi = (float(v) for v in np.percentile(i, I_PERCENTILES))
    i_min = max(0.0, lo * (1.0 - I_MARGIN) - I_MARGIN_DN)
    i_max = min(255.0, hi * (1.0 + I_MARGIN) + I_MARGIN_DN)
    if max(lo - i_min, i_max - hi) <= hi - lo:
        coeffs, *_ = np.linalg.lstsq(A, rgb, rcond=None)
    else:
        # A patch of nearly one brightness: the accepted range would reach farther beyond it than
        # it spans, and a curvature fitted over a few DN is its noise extrapolated (module
        # docstring). The straight curve (one chromaticity) holds under shading until a channel
        # saturates.
        line = (i @ rgb) / (i @ i)
        coeffs = np.vstack([np.zeros(3), line])
        i_max = max(i_max, min(255.0, 255.0 / float(line.max())))
    err, _ = class_errors(coeffs, p)
    threshold = margin * float(np.percentile(err, percentile))
    threshold = max(threshold, 1.0)  # a perfectly flat synthetic patch still needs a bound
    if i_max <= i_min:
        i_max = min(255.0, i_min + 1.0)
    return ColourClass(name, (tuple(coeffs[0]), tuple(coeffs[1])), threshold, i_min, i_max)


def learn(samples: Mapping[str, Sequence[np.ndarray]], *, percentile: float = THRESHOLD_PERCENTILE,
          margin: float = THRESHOLD_MARGIN, blobs: Mapping[str, Sequence[str]] | None = None) -> ColourModel:
    """A model with one class per entry of `samples` (class name -> list of N×3 BGR pixel arrays),
    in the mapping's order, each fitted by `fit_class`, then tightened where a class takes more
    than MAX_STOLEN of another class's training pixels (module docstring). blobs: class name ->
    the blobs it makes (`ColourClass.blobs`; unnamed classes by their names)."""
    unknown = sorted(set(blobs or {}) - set(samples))
    if unknown:
        raise ValueError(f"blobs given for {', '.join(unknown)}, which have no training pixels")
    if not samples:
        raise ValueError("learn needs training pixels for at least one colour class")
    pixels: dict[str, np.ndarray] = {}
    for name, arrays in samples.items():
        arrays = [_as_pixels(a, f"colour class {name}") for a in arrays]
        arrays = [a for a in arrays if len(a)]
        if not arrays:
            raise ValueError(f"colour class {name}: no training pixels")
        pixels[name] = np.concatenate(arrays).astype(np.uint8, copy=False)
    classes = [replace(fit_class(name, p, percentile=percentile, margin=margin), blobs=tuple((blobs or {}).get(name, ())))
               for name, p in pixels.items()]
    names = list(pixels)
    bright = {name: p.astype(np.float64).sum(axis=1) / 3.0 for name, p in pixels.items()}
    own_err = {name: class_errors(c.coeffs, pixels[name])[0] for name, c in zip(names, classes)}
    floor = {name: float(np.percentile(e, MIN_PERCENTILE)) for name, e in own_err.items()}
    for _ in range(30):
        model = ColourModel(tuple(classes))
        changed = False
        for b, name_b in enumerate(names):
            got = _classify_pixels(model, pixels[name_b])
            for a in range(len(classes)):
                stolen = got == a + 1
                if a == b or np.count_nonzero(stolen) <= MAX_STOLEN * len(got):
                    continue
                c = classes[a]
                # Every curve meets the others near black, so the overlap is usually with a
                # darker class: cut it off at the brightness of what is stolen, if that keeps
                # most of the class; otherwise tighten the threshold.
                ib = bright[name_b][stolen]
                cut = float(np.percentile(ib, 99.5)) + 1.0
                keep = float(np.mean(bright[c.name] >= cut))
                if cut > c.i_min and cut < c.i_max and keep >= MIN_KEPT and np.median(ib) < np.median(bright[c.name]):
                    classes[a] = replace(c, i_min=cut)
                    changed = True
                else:
                    new = max(c.threshold * 0.8, floor[c.name])
                    if new < c.threshold:
                        classes[a] = replace(c, threshold=new)
                        changed = True
            if changed:
                break
        if not changed:
            break
    return ColourModel(tuple(classes))


# -- eq. 3: classification -------------------------------------------------------------------


def _classify_pixels(model: ColourModel, pixels_bgr: np.ndarray) -> np.ndarray:
    """N uint8 labels of N×3 BGR pixels (any numeric dtype), by eq. 3 and the rules above."""
    c2, c1, inv, lo, hi = model._arrays
    p = np.asarray(pixels_bgr, dtype=np.float32)
    i = p.sum(axis=1, dtype=np.float32) / np.float32(3.0)
    best = np.full(len(p), np.inf, dtype=np.float32)
    label = np.zeros(len(p), dtype=np.uint8)
    i2 = i * i
    for k in range(len(model.classes)):
        model_bgr = i2[:, None] * c2[k] + i[:, None] * c1[k]
        d = p - model_bgr
        ratio = np.einsum("ij,ij->i", d, d) * inv[k]
        ok = (ratio < 1.0) & (i >= lo[k]) & (i <= hi[k]) & (ratio < best)
        best[ok] = ratio[ok]
        label[ok] = k + 1
    return label


def classify(model: ColourModel, image_bgr: np.ndarray) -> np.ndarray:
    """H×W uint8 class labels of an H×W×3 BGR image by the direct formula (eq. 3): 0 = none,
    k = model.classes[k − 1]. Exact but slow; the tracker uses `ColourLUT`, which agrees."""
    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"classify needs an H×W×3 BGR image, not {img.shape}")
    return _classify_pixels(model, img.reshape(-1, 3)).reshape(img.shape[:2])


@dataclass(frozen=True, eq=False)
class ColourLUT:
    """eq. 3 tabulated over a quantised RGB cube.

    table: uint8, 2^(3·bits) entries. With bits = 8 the index is the pixel's 24-bit value
    b | g << 8 | r << 16 and the table is exact; with fewer bits it is
    (b >> s) | (g >> s) << bits | (r >> s) << 2·bits, s = 8 − bits, evaluated at cell centres.
    """

    table: np.ndarray
    bits: int

    @classmethod
    def build(cls, model: ColourModel, bits: int = 8) -> "ColourLUT":
        if not 4 <= bits <= 8:
            raise ValueError(f"colour LUT bits must be 4–8, not {bits}")
        if bits == 8:
            return cls(_exact_table(model), 8)
        n = 1 << bits
        s = 8 - bits
        levels = (np.arange(n, dtype=np.float32) * (1 << s) + ((1 << s) - 1) / 2.0).astype(np.float32)
        table = np.empty(n ** 3, dtype=np.uint8)
        # One slab of constant r at a time (n² colours): bounded memory, whole-array numpy.
        g, b = np.meshgrid(levels, levels, indexing="ij")            # index = b + g·n
        slab = np.empty((n * n, 3), dtype=np.float32)
        slab[:, 0] = b.ravel()
        slab[:, 1] = g.ravel()
        for r in range(n):
            slab[:, 2] = levels[r]
            table[r * n * n:(r + 1) * n * n] = _classify_pixels(model, slab)
        table.setflags(write=False)
        return cls(table, bits)

    def index(self, image_bgr: np.ndarray) -> np.ndarray:
        """H×W table indices of an H×W×3 BGR uint8 image (a view into a larger one is fine)."""
        if self.bits == 8:
            # BGR -> BGRA makes each pixel one little-endian uint32 b | g<<8 | r<<16 | a<<24.
            packed = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2BGRA).view(np.uint32)[..., 0]
            return packed & np.uint32(0xFFFFFF)
        s, n = 8 - self.bits, self.bits
        q = image_bgr >> s
        return q[..., 0].astype(np.uint32) | (q[..., 1].astype(np.uint32) << n) | (q[..., 2].astype(np.uint32) << 2 * n)

    def classify(self, image_bgr: np.ndarray) -> np.ndarray:
        """H×W uint8 labels of an H×W×3 BGR uint8 image, as `classify` gives them."""
        return np.take(self.table, self.index(image_bgr))


def _exact_table(model: ColourModel) -> np.ndarray:
    """The 2²⁴-entry table of eq. 3, evaluating only colours some class can accept.

    A colour (r, g, b) with s = r + g + b is accepted by a class only if i = s/3 lies in the
    class's brightness range and the colour lies within ρ = √threshold of the curve point at i,
    so |r − r̂| < ρ and |g − ĝ| < ρ. For each integer s in range the candidates are therefore the
    integer (r, g) within ⌈ρ⌉ of the rounded curve point, b = s − r − g: a superset of every
    class's accepted set, a few per cent of the cube. The formula decides on those; every other
    colour is no class. Exact, and ~10 times faster than evaluating the whole cube.
    """
    table = np.zeros(1 << 24, dtype=np.uint8)
    mark = np.zeros(1 << 24, dtype=bool)            # candidates of any class, each once
    for c in model.classes:
        s = np.arange(math.ceil(3.0 * c.i_min), math.floor(3.0 * c.i_max) + 1, dtype=np.int32)
        if len(s) == 0:
            continue
        i = s / 3.0
        coef = np.asarray(c.coeffs, dtype=np.float64)
        curve_r = np.rint(coef[0, 0] * i * i + coef[1, 0] * i).astype(np.int32)
        curve_g = np.rint(coef[0, 1] * i * i + coef[1, 1] * i).astype(np.int32)
        rad = int(math.ceil(math.sqrt(c.threshold)))
        d = np.arange(-rad, rad + 1, dtype=np.int32)
        dr, dg = (a.ravel() for a in np.meshgrid(d, d, indexing="ij"))
        keep = dr * dr + dg * dg <= (rad + 1) * (rad + 1)          # a disc of (r, g) offsets, not the square
        dr, dg = dr[keep], dg[keep]
        r = curve_r[:, None] + dr
        g = curve_g[:, None] + dg
        b = s[:, None] - r - g
        ok = (r >= 0) & (r <= 255) & (g >= 0) & (g <= 255) & (b >= 0) & (b <= 255)
        mark[b[ok] | (g[ok] << 8) | (r[ok] << 16)] = True
    idx = np.flatnonzero(mark)
    if len(idx):
        colours = np.column_stack([idx & 0xFF, (idx >> 8) & 0xFF, idx >> 16])   # BGR
        table[idx] = _classify_pixels(model, colours)
    table.setflags(write=False)
    return table


def lut_disagreement(model: ColourModel, image_bgr: np.ndarray, bits: int) -> float:
    """Fraction of the image's pixels where the `bits` LUT and the direct formula differ."""
    direct = classify(model, image_bgr)
    return float(np.count_nonzero(model.lut(bits).classify(image_bgr) != direct)) / direct.size


# -- training pixels -------------------------------------------------------------------------


def region_pixels(image_bgr: np.ndarray, x: int, y: int, w: int, h: int) -> np.ndarray:
    """N×3 BGR uint8 pixels of the rectangle (x, y, w, h) px of an H×W×3 image (for
    ``colours learn --region``); ValueError when it is empty or leaves the image."""
    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"region_pixels needs an H×W×3 BGR image, not {img.shape}")
    H, W = img.shape[:2]
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
        raise ValueError(f"region x={x} y={y} w={w} h={h} is empty or outside the {W}×{H} image")
    return np.ascontiguousarray(img[y:y + h, x:x + w].reshape(-1, 3))


def point_pixels(image_bgr: np.ndarray, x: int, y: int, *, chroma_tol: float = 10.0, reach_px: int = 60,
                 blur_px: float = 1.0, min_brightness: float = 12.0) -> np.ndarray:
    """N×3 BGR uint8 pixels of the patch a click at (x, y) px points at (for ``colours learn
    --point``): the pixels connected to it whose chromaticity (b, g, r)/(b + g + r), in 1/255,
    is within `chroma_tol` of the clicked pixel's on every channel, within `reach_px` of the
    click, and not darker than `min_brightness` DN (where chromaticity is noise). Chromaticity,
    because eq. 1 follows a colour through its shading: a hand's lit and shaded sides are one
    patch, its edge against a shirt is not. The fill runs on a copy smoothed by `blur_px` (so
    sensor noise does not stop it); the pixels returned are the image's own. ValueError when the
    point is outside the image or too dark to have a colour."""
    img = np.ascontiguousarray(np.asarray(image_bgr))
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"point_pixels needs an H×W×3 BGR image, not {img.shape}")
    H, W = img.shape[:2]
    if not (0 <= x < W and 0 <= y < H):
        raise ValueError(f"point x={x} y={y} is outside the {W}×{H} image")
    x0, y0 = max(0, x - reach_px), max(0, y - reach_px)
    x1, y1 = min(W, x + reach_px + 1), min(H, y + reach_px + 1)
    crop = img[y0:y1, x0:x1]
    f = crop.astype(np.float32)
    if blur_px > 0:
        f = cv2.GaussianBlur(f, (0, 0), blur_px)
    total = f.sum(axis=2, keepdims=True)
    if total[y - y0, x - x0, 0] / 3.0 < min_brightness:
        raise ValueError(f"point x={x} y={y} is too dark ({total[y - y0, x - x0, 0] / 3.0:.0f} DN) to have a "
                         f"colour; click a lit part of the patch")
    chroma = np.clip(255.0 * f / np.maximum(total, 1.0), 0, 255).astype(np.uint8)
    chroma[total[..., 0] / 3.0 < min_brightness] = 0            # too dark: never joined
    mask = np.zeros((crop.shape[0] + 2, crop.shape[1] + 2), np.uint8)
    d = (chroma_tol,) * 3
    cv2.floodFill(chroma, mask, (x - x0, y - y0), (0, 0, 0), d, d,
                  4 | cv2.FLOODFILL_MASK_ONLY | cv2.FLOODFILL_FIXED_RANGE | (255 << 8))
    inside = mask[1:-1, 1:-1] > 0
    yy, xx = np.mgrid[y0:y1, x0:x1]
    inside &= (xx - x) ** 2 + (yy - y) ** 2 <= reach_px ** 2     # a disc, not the crop's square
    return np.ascontiguousarray(crop[inside])


def label_samples(image_bgr: np.ndarray, labels: np.ndarray, *, erode_px: int = 1,
                  max_per_class: int = 4000, parts: Mapping[str, tuple[str, ...]] = CLASS_PARTS
                  ) -> dict[str, np.ndarray]:
    """Training pixels per class (`parts` order: CLASS_PARTS, or CAP_CLASS_PARTS for a performer
    in a cap) from one simulator frame: H×W×3 BGR uint8 image and its H×W uint8 part labels
    (hal.sim.truth.PART_NAMES). class name -> N×3 BGR.

    Pixels within `erode_px` of another label are left out (the lens blur mixes colours there);
    at most `max_per_class` pixels per class, evenly subsampled.
    """
    from hal.sim.truth import PART_NAMES

    part_label = {name: k + 1 for k, name in enumerate(PART_NAMES)}
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * erode_px + 1, 2 * erode_px + 1)) if erode_px > 0 else None
    out: dict[str, np.ndarray] = {}
    for cname, members in parts.items():
        lut = np.zeros(256, dtype=np.uint8)
        lut[[part_label[p] for p in members]] = 255
        mask = cv2.LUT(labels, lut)
        if kernel is not None:
            mask = cv2.erode(mask, kernel)
        px = image_bgr[mask > 0]
        if len(px) > max_per_class:
            px = px[np.linspace(0, len(px) - 1, max_per_class).astype(np.intp)]
        out[cname] = np.ascontiguousarray(px)
    return out


def take_samples(take_dir: str | os.PathLike, *, frames: Sequence[int] | None = None, erode_px: int = 1,
                 max_per_class: int = 4000) -> dict[str, list[np.ndarray]]:
    """Training pixels per class from a recorded sim:// take's label images (class name -> one
    N×3 BGR array per frame used), in CLASS_PARTS order: head and hands train skin, feet sock,
    torso and arms shirt, pelvis and legs trousers (`label_samples` per frame).

    A take of a performer in a cap (``sim://?cap=on``) trains a class "cap" from the head
    (`CAP_CLASS_PARTS`; learn it with blobs = ["head"]: `take_blobs`), skin from the hands.
    `frames`: which frame indices (default: all). ConfigError when the take has no label images.
    """
    from hal.take import Take

    take = Take(take_dir)
    if not take.info.labels:
        raise ConfigError(f"take {take_dir}: has no label images (record a sim:// camera to learn colours from it)")
    parts = take_parts(take.info.camera)
    out: dict[str, list[np.ndarray]] = {c: [] for c in parts}
    for index in (range(len(take)) if frames is None else frames):
        labels = take.labels(index)
        if labels is None:
            continue
        got = label_samples(take.image(index), labels, erode_px=erode_px, max_per_class=max_per_class, parts=parts)
        for cname, px in got.items():
            if len(px):
                out[cname].append(px)
    return out


def take_parts(camera_url: str) -> dict[str, tuple[str, ...]]:
    """Which simulator parts train which class for a take recorded from `camera_url`."""
    from hal.camera import parse_camera_url

    try:
        capped = bool(parse_camera_url(camera_url).options.get("cap")) if camera_url.startswith("sim:") else False
    except Exception:       # a take of another blobcap's options: the plain wardrobe
        capped = False
    return CAP_CLASS_PARTS if capped else CLASS_PARTS


def take_blobs(camera_url: str) -> dict[str, tuple[str, ...]]:
    """The classes' blobs for a take from `camera_url`: {"cap": ("head",)} in a cap, else {}."""
    return {"cap": ("head",)} if take_parts(camera_url) is CAP_CLASS_PARTS else {}


# -- file ------------------------------------------------------------------------------------


# -- what a learned model is worth ------------------------------------------------------------

TWO_COLOURS_FISHER = 5.0
TWO_COLOURS_MIN_SHARE = 0.1


@dataclass(frozen=True)
class ClassReport:
    """How one learned class fits its training pixels. pixels: how many; error_median_dn2,
    error_p99_dn2: its eq. 3 errors on them (DN²); threshold_dn2; own: the share of them the
    model labels as this class; taken: class name (or "none") -> the share labelled so instead;
    two_colours: None, or (share of the smaller colour, separation) when its pixels hold two
    colours (a cap and hands trained as one "skin"): see `two_colours`."""

    name: str
    pixels: int
    error_median_dn2: float
    error_p99_dn2: float
    threshold_dn2: float
    own: float
    taken: dict[str, float]
    two_colours: tuple[float, float] | None


def two_colours(pixels_bgr: np.ndarray) -> tuple[float, float]:
    """(share of the smaller group, separation) when `pixels_bgr` (N×3) are split into the two
    most different chromaticities (k-means on (b, g, r)/(b + g + r), which eq. 1's brightness
    curve does not model): separation is the distance between the groups' centres over their
    RMS spread. One colour under two lights measured 1.5–3.9 (the simulator's classes, the
    Pose2Sim demo's skin, shorts and cap); a cyan cap and skin trained as one class, 8.9."""
    p = _as_pixels(pixels_bgr, "pixels").astype(np.float32)
    chrom = p / np.maximum(p.sum(axis=1, keepdims=True), 1.0)
    if len(chrom) < 20:
        return 0.0, 0.0
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-5)
    cv2.setRNGSeed(0)      # k-means++ seeding: the same answer for the same pixels
    _, lab, _ = cv2.kmeans(chrom, 2, None, crit, 3, cv2.KMEANS_PP_CENTERS)
    lab = lab.ravel()
    groups = [chrom[lab == k] for k in (0, 1)]
    if min(len(g) for g in groups) < 2:
        return 0.0, 0.0
    mu = [g.mean(axis=0) for g in groups]
    spread = [float(np.sqrt(((g - m) ** 2).sum(axis=1).mean())) for g, m in zip(groups, mu)]
    pooled = math.sqrt((spread[0] ** 2 + spread[1] ** 2) / 2.0)
    share = min(len(g) for g in groups) / len(chrom)
    return share, float(np.linalg.norm(mu[0] - mu[1]) / max(pooled, 1e-9))


def diagnose(model: ColourModel, samples: Mapping[str, Sequence[np.ndarray]]) -> tuple[ClassReport, ...]:
    """A `ClassReport` per class of `model` that has training pixels in `samples` (the pixels it
    was learned from; a class without any, e.g. one kept from an earlier model, is not reported,
    but still counts as one that may take the others' pixels)."""
    out = []
    for k, c in enumerate(model.classes):
        if not samples.get(c.name):
            continue
        p = np.concatenate([_as_pixels(a, f"colour class {c.name}") for a in samples[c.name]]).astype(np.uint8)
        err, _ = class_errors(c.coeffs, p)
        got = _classify_pixels(model, p)
        taken = {("none" if j == 0 else model.classes[j - 1].name): float(np.mean(got == j))
                 for j in range(len(model.classes) + 1) if j != k + 1 and np.any(got == j)}
        share, sep = two_colours(p)
        split = (share, sep) if sep >= TWO_COLOURS_FISHER and share >= TWO_COLOURS_MIN_SHARE else None
        out.append(ClassReport(c.name, len(p), float(np.median(err)), float(np.percentile(err, 99)), c.threshold,
                               float(np.mean(got == k + 1)), taken, split))
    return tuple(out)


def report_lines(reports: Sequence[ClassReport]) -> list[str]:
    """What `colours learn` (and the console) show of `diagnose`'s reports: a table of each
    class's pixels, training error, threshold, the share it keeps and who takes the rest, then a
    "warning: ..." line per class that holds two colours or whose pixels another class takes."""
    lines = [f"{'class':<10} {'pixels':>7} {'error DN²':>15} {'threshold':>9} {'own':>6}  taken by others"]
    for r in reports:
        others = ", ".join(f"{k} {v:.1%}" for k, v in sorted(r.taken.items(), key=lambda kv: -kv[1]) if v >= 0.001)
        lines.append(f"{r.name:<10} {r.pixels:>7} {r.error_median_dn2:>6.0f} / {r.error_p99_dn2:>6.0f} "
                     f"{r.threshold_dn2:>9.0f} {r.own:>6.1%}  {others or '-'}")
    lines.append("(error DN²: median / 99th percentile of the class's training pixels; own: the share of them "
                 "it keeps)")
    for r in reports:
        if r.two_colours is not None:
            lines.append(f"warning: class {r.name} holds two colours ({r.two_colours[0]:.0%} of its pixels apart from "
                         f"the rest, separation {r.two_colours[1]:.1f}): its threshold ({r.threshold_dn2:.0f} DN²) "
                         f"spans both and will take other colours; train each as a class of its own")
        for other, share in r.taken.items():
            if other != "none" and share > 0.05:
                lines.append(f"warning: class {other} takes {share:.0%} of {r.name}'s training pixels: the two "
                             f"colours overlap; give regions that hold only each class, or expect the tracker "
                             f"to tell them apart by place alone")
    return lines


def save_colours(model: ColourModel, path: str | os.PathLike) -> None:
    """Write `model` as readable TOML (module docstring), atomically."""
    data: dict[str, Any] = {"kind": KIND, "version": VERSION, "classes": {}}
    for c in model.classes:
        data["classes"][c.name] = {"coeffs": [list(c.coeffs[0]), list(c.coeffs[1])], "threshold": float(c.threshold),
                                   "i_min": float(c.i_min), "i_max": float(c.i_max)}
        if c.blobs:
            data["classes"][c.name]["blobs"] = list(c.blobs)
    text = ("# blobcap colour model (paper eq. 1-3): per class r^(i) = R2 i^2 + R1 i, etc., i = (r+g+b)/3;\n"
            "# coeffs = [[R2, G2, B2], [R1, G1, B1]]; a pixel is in the class when its squared error (DN^2)\n"
            "# is below threshold and i_min <= i <= i_max.\n") + tomlw.dumps(data)
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)


def load_colours(path: str | os.PathLike) -> ColourModel:
    """Read a colour model TOML; ConfigError naming the file (and the key) on any problem."""
    p = Path(path)
    what = f"colours file {p}"
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what}: not found; learn a colour model first") from None
    except IsADirectoryError:
        raise ConfigError(f"{what}: is a directory, not a colour model TOML") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what}: not a text file (is it a background .npz?)") from None
    except OSError as exc:
        raise ConfigError(f"{what}: cannot read it ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what}: not valid TOML ({' '.join(str(exc).split())})") from None
    if data.get("kind") != KIND:
        raise ConfigError(f"{what}: not a blobcap colour model (no kind = {KIND!r})")
    if data.get("version") != VERSION:
        raise ConfigError(f"{what}: colour model version {data.get('version')!r}, this blobcap reads version {VERSION}")
    tables = data.get("classes")
    if not isinstance(tables, dict) or not tables:
        raise ConfigError(f"{what}: no [classes.NAME] tables")
    # One table per class, ColourClass's fields (hal.config: unknown, missing and mistyped keys
    # named at classes.NAME.KEY); the table's name is the class's.
    classes = [from_table(ColourClass, t, what, path=f"classes.{name}", name=name) for name, t in tables.items()]
    try:
        return ColourModel(tuple(classes))
    except ValueError as exc:
        raise ConfigError(f"{what}: {exc}") from None

